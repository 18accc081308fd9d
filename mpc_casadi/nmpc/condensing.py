"""The condensed QP of a step (integration, sensitivities, condensing) as one CasADi function."""

from __future__ import annotations

import casadi as ca
import numpy as np

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.casadi_compile import maybe_compile
from mpc_casadi.nmpc.transcription import Linearization, MultipleShootingOCP, SubQP

#: Relative agreement with :meth:`MultipleShootingOCP.condensed` required by the self-check.
SELF_CHECK_RTOL = 1e-9

#: The generated-C condensing is used up to ``Nc·nu ≤ COMPILED_MAX_MOVES_PER_STATE·(nz + nu)``.
#: Measured (Delphin2 RTI, nz + nu = 10, CPU per step against the numpy condensing): Nc = 8,
#: 0.8× at N = 50 and 0.7× at N = 200; Nc = N = 50, 1.2×; Nc = N = 200, 4.3× (the dense
#: products of the generated code grow with (Nc·nu)² per interval).
COMPILED_MAX_MOVES_PER_STATE = 2.0


def compiled_condensing_pays(ocp: MultipleShootingOCP) -> bool:
    """Whether the generated-C condensing was measured faster than numpy for this size."""
    return ocp.n_du <= COMPILED_MAX_MOVES_PER_STATE * (ocp.nz + ocp.nu)


class CasadiCondensing:
    """:meth:`MultipleShootingOCP.condensed` for OCPs without state bounds or soft constraints.

    One CasADi function maps ``(Z, U, u_prev)`` to the condensed QP: the interval Jacobians,
    the forward recursion ``W_{i+1} = A_i W_i + E_i`` of ``[Γ | Ψ | c]``, the output and state
    cost products, the gradient, its maps of ``δz_0`` and ``r``, and the input rows' right-hand
    sides (``compile=True``: generated C). The numpy loop of the reference implementation
    becomes a fixed CasADi expression graph.

    Use :meth:`build`, which returns None when the OCP has features this function does not
    model, or when the function does not reproduce the reference on a test point (then the
    controller keeps the numpy condensing: a feature added to the reference is never
    silently dropped).

    The controller uses it with ``NMPCSettings(compile=True)`` only. Measured on the Delphin2
    RTI (N = 50; median step CPU time, loaded 2-core machine): Nc = 8, 1.0 ms compiled against
    1.25–1.36 ms with the numpy condensing; in CasADi's virtual machine (not compiled) it was
    slower than numpy (Nc = N: 4.6 against 3.5 ms; N = 200, Nc = 8: 2.9 against 2.6 ms).
    """

    def __init__(self, ocp: MultipleShootingOCP, compile: bool = False) -> None:
        self.ocp = ocp
        N, Nc, nz, nu, ny, nx = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx
        nU = ocp.n_du
        ncol = nU + nz + 1
        Zs, Us, up = ca.MX.sym("Z", nz, N + 1), ca.MX.sym("U", nu, Nc), ca.MX.sym("u_prev", nu)
        Uint = ca.horzcat(*[Us[:, int(j)] for j in ocp.cidx])
        zf, Aj, Bj = ocp.jac_map(Zs[:, :N], Uint, ca.DM(0, N))  # no model parameters here
        y, Cj = ocp.out_map(Zs[:, 1:], ca.DM(0, N))
        W = ca.horzcat(ca.MX.zeros(nz, nU), ca.MX.eye(nz), ca.MX.zeros(nz, 1))
        Ws, CWs = [], []
        for i in range(N):
            j = int(ocp.cidx[i])
            a = zf[:, i] - Zs[:, i + 1]
            E = ca.horzcat(ca.MX.zeros(nz, j * nu), Bj[:, i * nu : (i + 1) * nu],
                           ca.MX.zeros(nz, nU - (j + 1) * nu + nz), a)
            W = ca.mtimes(Aj[:, i * nz : (i + 1) * nz], W) + E
            Ws.append(W)
            CWs.append(ca.mtimes(Cj[:, i * nz : (i + 1) * nz], W))
        CW = ca.vertcat(*CWs)  # (N·ny, ncol), node-major as the numpy reshape
        qw = ca.DM(ocp.Qw.reshape(-1))
        Phi = CW[:, :nU]
        PhiQ = ca.mtimes(ca.diag(qw), Phi)
        e0 = ca.vec(y) + CW[:, -1]
        H = ca.mtimes(PhiQ.T, Phi) + ca.DM(ocp.Hu)
        u = ca.vec(Us)
        du = ca.mtimes(ca.DM(ocp.D), u) - ca.vertcat(up, ca.MX.zeros(nU - nu, 1))
        gu = ca.mtimes(ca.DM(ocp.D).T, ca.DM(ocp.Rbar) * du)
        gu += ca.DM(ocp.Wubar) * (u - ca.DM(np.tile(ocp.u_ref, Nc)))
        q0 = ca.mtimes(PhiQ.T, e0) + gu
        Qz = ca.mtimes(PhiQ.T, CW[:, nU : nU + nz])
        Qr = -sum(PhiQ[i * ny : (i + 1) * ny, :].T for i in range(N))
        if np.any(ocp.Wx > 0):
            Gx = ca.vertcat(*[Wi[:nx, :] for Wi in Ws])  # (N·nx, ncol)
            GxW = ca.mtimes(ca.diag(ca.DM(np.tile(ocp.Wx, N))), Gx[:, :nU])
            H += ca.mtimes(GxW.T, Gx[:, :nU])
            ex = ca.vec(Zs[:nx, 1:]) + Gx[:, -1] - ca.DM(np.tile(ocp.x_ref, N))
            q0 += ca.mtimes(GxW.T, ex)
            Qz += ca.mtimes(GxW.T, Gx[:, nU : nU + nz])
        H = 0.5 * (H + H.T)
        if ocp.G_in.shape[0]:
            h = ca.DM(ocp.h0_in) + ca.mtimes(ca.DM(ocp.Gam_in), up) - ca.mtimes(
                ca.DM(ocp.G_in), u)
        else:
            h = ca.MX.zeros(0, 1)
        outs = [ca.vec(H), q0, ca.vec(Qz), ca.vec(Qr), ca.vertcat(*[ca.vec(w) for w in Ws]), h]
        outs = [ca.densify(o) for o in outs]
        sizes = [int(o.numel()) for o in outs]
        bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self._split = [slice(bounds[i], bounds[i + 1]) for i in range(len(outs))]
        fun = ca.Function("nmpc_condensed_qp", [Zs, Us, up], [ca.vertcat(*outs)],
                          ["Z", "U", "u_prev"], ["qp"])
        self.prepare_fn = maybe_compile(fun, "nmpc_condensed_qp", compile or ocp.settings.compile)
        self._call = BufferedCall(self.prepare_fn, ((N + 1, nz), (Nc, nu), (nu,)))
        self._ncol = ncol

    @classmethod
    def build(cls, ocp: MultipleShootingOCP, Z: np.ndarray, U: np.ndarray,
              u_prev: np.ndarray) -> CasadiCondensing | None:
        """The CasADi condensing of ``ocp`` if it reproduces the reference at ``(Z, U)``."""
        if ocp.n_slack or ocp.state_bounds is not None:
            return None
        try:
            cand = cls(ocp)
            ref = ocp.condensed(ocp.linearize(Z, U), u_prev)
            new = cand.subproblem(Z, U, u_prev)
        except Exception:  # any mismatch of structure: keep the reference implementation
            return None
        for name in ("P", "q0", "Qz", "Qr", "G", "h0", "Hz"):
            a, b = getattr(ref, name), getattr(new, name)
            if (a is None) != (b is None):
                return None
            if a is None:
                continue
            if a.shape != b.shape or not np.all(np.isfinite(b)):
                return None
            scale = max(1.0, float(np.abs(a).max(initial=0.0)))
            if float(np.abs(a - b).max(initial=0.0)) > SELF_CHECK_RTOL * scale:
                return None
        return cand

    def subproblem(self, Z: np.ndarray, U: np.ndarray, u_prev: np.ndarray) -> SubQP:
        """The condensed :class:`SubQP` along ``(Z, U)`` (one call of :attr:`prepare_fn`)."""
        ocp = self.ocp
        N, nz, nU, ny = ocp.N, ocp.nz, ocp.n_du, ocp.ny
        packed = self._call(Z, U, u_prev)[0]
        s = self._split
        H = packed[s[0]].reshape(nU, nU).T.copy()
        q0 = packed[s[1]].copy()
        Qz = packed[s[2]].reshape(nz, nU).T.copy()
        Qr = packed[s[3]].reshape(ny, nU).T.copy()
        W = packed[s[4]].reshape(N, self._ncol, nz).transpose(0, 2, 1)
        Gam = np.ascontiguousarray(W[:, :, :nU])
        Psi = np.ascontiguousarray(W[:, :, nU : nU + nz])
        c = np.ascontiguousarray(W[:, :, -1])
        lin = Linearization(Z.copy(), U.copy(), None, None, None, None, None)  # type: ignore[arg-type]
        has_g = ocp.G_in.shape[0] > 0
        convex = True if ocp._hu_definite else None
        return SubQP(
            "condensed", H, q0, Qz, Qr,
            ocp._G_in_cond.copy() if has_g else None, packed[s[5]].copy() if has_g else None,
            ocp._Hz_in if has_g else None, None, None, None, lin, nU, 0,
            (Psi, Gam, c), convex=convex,
        )


__all__ = [
    "COMPILED_MAX_MOVES_PER_STATE",
    "SELF_CHECK_RTOL",
    "CasadiCondensing",
    "compiled_condensing_pays",
]
