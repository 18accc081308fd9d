"""Frozen copy of mpc_casadi/nmpc/structured.py at 0855a81 (before the speed work)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.casadi_compile import maybe_compile
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.nmpc.transcription import MultipleShootingOCP
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.staged import StageStructure, staged_qp

#: ``formulation="auto"`` picks the structured QP when ``Nc·nu > AUTO_MOVES_PER_STATE·(nz + nu)``
#: (see :func:`auto_formulation`). Measured on the Delphin2 RTI (nz + nu = 10; CPU ms per step,
#: condensed with DAQP against structured with HPIPM, loaded 2-core machine): Nc = N = 100,
#: 5.0 against 7.2; Nc = N = 200, 59 against 14; Nc = 8, condensed cheaper at every N ≤ 400.
AUTO_MOVES_PER_STATE = 25.0


class FormulationNotSupportedError(ValidationError):
    """A feature of the OCP that a QP formulation does not handle yet."""


def auto_formulation(N: int, Nc: int, nz: int, nu: int, has_soft: bool) -> str:
    """The formulation ``"auto"`` resolves to: ``"structured"`` or ``"condensed"``.

    The condensed QP has ``Nc·nu`` variables and a dense Hessian: its solve grows with
    ``(Nc·nu)³`` and its condensing with ``N·nz²·Nc·nu``; the structured QP's Riccati solve
    grows with ``N·(nz + 2nu)³`` and pays a fixed overhead per call (CasADi's HPIPM plugin
    builds its workspace in every call). The rule: structured when
    ``Nc·nu > AUTO_MOVES_PER_STATE·(nz + nu)`` (many free moves), condensed otherwise
    (Delphin2, nz + nu = 10: condensed up to Nc = 125, structured beyond). Soft output
    constraints are not supported by the structured form yet: always condensed then.
    """
    del N
    if has_soft:
        return "condensed"
    return "structured" if Nc * nu > AUTO_MOVES_PER_STATE * (nz + nu) else "condensed"


def resolve_formulation(formulation: str, ocp: MultipleShootingOCP, backend: str | None) -> str:
    """The QP form a controller uses: ``formulation`` with ``"auto"`` decided.

    ``"auto"`` becomes ``"structured"`` only when :func:`auto_formulation` says so and the
    backend can use it (None: HPIPM is chosen, ``"hpipm"``, or a backend that takes sparse
    data); otherwise ``"condensed"``.
    """
    from mpc_casadi.qp.solvers import get_backend, structured_backends

    choice = formulation
    if formulation == "auto":
        if backend is None:
            usable = bool(structured_backends())
        else:
            usable = backend in structured_backends() or get_backend(backend).accepts_sparse
        choice = auto_formulation(ocp.N, ocp.Nc, ocp.nz, ocp.nu, bool(ocp.n_slack))
        # the structured form does not take model parameters yet
        choice = choice if usable and not getattr(ocp, "n_p", 0) else "condensed"
    if backend in structured_backends() and choice != "structured":
        raise FormulationNotSupportedError(
            f"backend {backend!r} solves stage-structured QPs only, not formulation "
            f"{choice!r}; use formulation='structured'"
        )
    return choice


def structured_default_backend() -> str:
    """``"hpipm"`` when CasADi's plugin loads here, else OSQP (sparse data)."""
    from mpc_casadi.qp.solvers import structured_backends

    return "hpipm" if "hpipm" in structured_backends() else "osqp"


@dataclass
class QPForm:
    """How a controller builds its QP subproblems (see :func:`choose_qp_form`)."""

    formulation: str
    structured: StructuredOCP | None = None
    condensing: object | None = None  # a mpc_casadi.nmpc.condensing.CasadiCondensing
    backend: str | None = None  # the backend to use instead of the default (None: keep it)


def choose_qp_form(ocp: MultipleShootingOCP, backend: str | None, z0: np.ndarray,
                   u0: np.ndarray) -> QPForm:
    """The QP builders of a controller: structured, generated-C condensing or numpy condensing.

    ``formulation="auto"`` is decided by :func:`resolve_formulation`; the structured form gets
    HPIPM when no backend is given; ``compile=True`` with few moves gets the generated-C
    condensing (:func:`~mpc_casadi.nmpc.condensing.compiled_condensing_pays`), self-checked
    against the numpy one at the initial guess ``(z0, u0)``.
    """
    from mpc_casadi.nmpc.condensing import CasadiCondensing, compiled_condensing_pays

    s = ocp.settings
    form = QPForm(resolve_formulation(s.formulation, ocp, backend))
    if s.solver == "ipopt":
        return form
    if form.formulation == "structured":
        form.structured = StructuredOCP(ocp)
        if backend is None:
            form.backend = structured_default_backend()
    elif (form.formulation == "condensed" and s.compile and not getattr(ocp, "n_p", 0)
          and compiled_condensing_pays(ocp)):  # the generated condensing has no parameters
        U0 = np.tile(u0, (s.Nc, 1))
        form.condensing = CasadiCondensing.build(ocp, ocp.simulate(z0, U0), U0 + 0.01, u0)
    return form


@dataclass
class StagePoint:
    """The trajectory a structured QP was built at (nodes ``Z`` 0…N, moves ``U``)."""

    Z: np.ndarray
    U: np.ndarray


class StructuredSubQP:
    """One structured QP subproblem, affine in ``δz_0`` (through ``b``) and ``r`` (through ``q``).

    Same interface as :class:`~mpc_casadi.nmpc.transcription.SubQP`: :meth:`vectors`,
    :meth:`template`, :meth:`problem`, :meth:`step`.
    """

    kind = "structured"
    n_slack = 0
    convex = True

    def __init__(self, owner: StructuredOCP, packed: np.ndarray, Z: np.ndarray,
                 U: np.ndarray) -> None:
        o = owner
        self._o = o
        self.lin = StagePoint(Z.copy(), U.copy())
        self.n_du = o.n_du
        s = o._split
        self.P = sp.csc_matrix((packed[s[0]].copy(), o.h_indices, o.h_indptr), shape=(o.n, o.n))
        self.q0 = packed[s[1]].copy()
        self.Qr = packed[s[2]].reshape(o.n, o.ny).copy()
        self.A = sp.csc_matrix((packed[s[3]].copy(), o.a_indices, o.a_indptr),
                               shape=(o.m_eq, o.n))
        self.b0 = packed[s[4]].copy()
        self.A0 = packed[s[5]].reshape(o.nz, o.nz).T.copy()  # ∂z_1/∂z_0
        self.h = packed[s[6]].copy() if o.m_in else None
        lb, ub = o.lb_template.copy(), o.ub_template.copy()
        lb[o.lb_idx] = packed[s[7]]
        ub[o.ub_idx] = packed[s[8]]
        self.lb, self.ub = lb, ub

    def vectors(self, dz0: np.ndarray, r: np.ndarray) -> dict[str, np.ndarray]:
        """The QP vectors for an initial-state step ``dz0`` and a set-point ``r``."""
        b = self.b0.copy()
        b[: self._o.nz] -= self.A0 @ dz0
        return {"q": self.q0 + self.Qr @ r, "b": b}

    def template(self) -> QPProblem:
        """The QP at ``δz_0 = 0``, r = 0 (a :class:`~mpc_casadi.qp.staged.StagedQP`)."""
        o = self._o
        return staged_qp(o.stages, P=self.P, q=self.q0, G=o.G if o.m_in else None, h=self.h,
                         A=self.A, b=self.b0, lb=self.lb, ub=self.ub)

    def problem(self, dz0: np.ndarray, r: np.ndarray) -> QPProblem:
        """The full QP for ``dz0`` and ``r``."""
        return self.template().with_vectors(self.vectors(dz0, r))

    def step(self, x: np.ndarray, dz0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The solution as ``(δU (Nc, nu), δZ (N+1, nz), ε)``."""
        o = self._o
        dZ = np.empty((o.N + 1, o.nz))
        dZ[0] = dz0
        dZ[1:] = x[o.dz_idx]
        return x[o.v_idx], dZ, np.zeros(0)


class StructuredOCP:
    """The QP of a :class:`MultipleShootingOCP` in stage structure (HPIPM's form).

    Stages k = 0…N with states ``x_k = [δz_k; s_k]`` (``s_k = δu_{k−1}``, the move applied on
    interval k−1; ``x_0`` eliminated: δz_0 enters ``b``) and inputs ``v_k = δu_k`` for k < Nc
    (none after: the state carries the held move), so Δu costs and rate limits are stage-wise.
    Variables ``[v_0, x_1, v_1, …, x_N]``; dynamics ``A_k x_k + B_k v_k − x_{k+1} = −a_k``;
    rate limits as rows of G, amplitude limits and state bounds as bounds. The QP has the same
    minimisers in ``(δU, δZ)`` as the condensed and sparse forms.

    One CasADi function (``compile=True``: generated C) maps ``(Z, U, u_prev)`` to every number
    of the QP (integration, sensitivities, Hessian and constraint nonzeros in CSC order, the
    gradient and its set-point map, bounds); the per-step Python work is slicing.
    """

    def __init__(self, ocp: MultipleShootingOCP, compile: bool = False) -> None:
        if ocp.n_slack:
            raise FormulationNotSupportedError(
                "soft output constraints are not supported by formulation 'structured' yet; "
                "use formulation='condensed' or 'sparse'"
            )
        if getattr(ocp, "n_p", 0):
            raise FormulationNotSupportedError(
                "model parameters are not supported by formulation 'structured' yet; "
                "use formulation='condensed' or 'sparse'"
            )
        self.ocp = ocp
        s = ocp.settings
        N, Nc, nz, nu, ny, nx = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx
        self.N, self.Nc, self.nz, self.nu, self.ny, self.nx = N, Nc, nz, nu, ny, nx
        self.n_du = Nc * nu
        ns = nz + nu
        nxk = [0] + [ns] * N
        nuk = [nu if k < Nc else 0 for k in range(N)] + [0]
        xoff, uoff, off = [], [], 0
        for k in range(N + 1):
            xoff.append(off)
            off += nxk[k]
            uoff.append(off)
            off += nuk[k]
        n = off
        self.n = n
        self.v_idx = np.array([[uoff[j] + i for i in range(nu)] for j in range(Nc)], dtype=int)
        self.dz_idx = np.array([[xoff[k] + i for i in range(nz)] for k in range(1, N + 1)],
                               dtype=int)
        s_idx = {k: [xoff[k] + nz + i for i in range(nu)] for k in range(1, N + 1)}
        # ---- symbols and the linearisation (the existing mapped Jacobian functions)
        Zs, Us, up = ca.MX.sym("Z", nz, N + 1), ca.MX.sym("U", nu, Nc), ca.MX.sym("u_prev", nu)
        Uint = ca.horzcat(*[Us[:, int(j)] for j in ocp.cidx])
        zf, Ajac, Bjac = ocp.jac_map(Zs[:, :N], Uint, ca.DM(0, N))  # no model parameters here
        y, Cjac = ocp.out_map(Zs[:, 1:], ca.DM(0, N))
        Rd, Wu, Wx = ocp.Rd, ocp.Wu, ocp.Wx
        Qw = ocp.Qw  # (N, ny)
        # ---- Hessian: blocks placed at (rows, cols); one permutation puts them in CSC order
        rows: list[int] = []
        cols: list[int] = []
        vals: list = []

        def put(r: list[int], c: list[int], block: ca.MX | np.ndarray) -> None:
            for cj in c:  # column-major, as ca.vec(block)
                for ri in r:
                    rows.append(ri)
                    cols.append(cj)
            vals.append(ca.vec(block if isinstance(block, ca.MX) else ca.DM(block)))

        R, W = np.diag(Rd), np.diag(Wu)
        Wxz = np.zeros(nz)
        Wxz[:nx] = Wx
        for k in range(N + 1):
            v = [uoff[k] + i for i in range(nuk[k])]
            if k >= 1:
                Ck = Cjac[:, (k - 1) * nz : k * nz]
                blk = ca.mtimes(Ck.T, ca.mtimes(ca.diag(ca.DM(Qw[k - 1])), Ck))
                blk += ca.diag(ca.DM(Wxz))
                dz = list(self.dz_idx[k - 1])
                put(dz, dz, blk)
                sk = s_idx[k]
                if k < Nc:
                    put(sk, sk, R)
                    put(sk, v, -R)
                    put(v, sk, -R)
                elif k < N:
                    put(sk, sk, W)
                else:
                    put(sk, sk, np.zeros((nu, nu)))
            if v:
                put(v, v, R + W)
        H = _sparse_matrix(n, n, rows, cols, vals)
        # ---- gradient (at r = 0) and its set-point map
        d = Us - ca.horzcat(up, Us[:, : Nc - 1])  # (nu, Nc): U_j − U_{j−1}
        Rdm, Wum, uref = ca.DM(Rd), ca.DM(Wu), ca.DM(ocp.u_ref)
        parts, idx = [], []
        for k in range(N + 1):
            if k < Nc:
                parts.append(Rdm * d[:, k] + Wum * (Us[:, k] - uref))
                idx += [uoff[k] + i for i in range(nu)]
            if 1 <= k < Nc:
                parts.append(-Rdm * d[:, k])
                idx += s_idx[k]
            elif Nc <= k < N:
                parts.append(Wum * (Us[:, Nc - 1] - uref))
                idx += s_idx[k]
            if k >= 1:
                Ck = Cjac[:, (k - 1) * nz : k * nz]
                gz = ca.mtimes(Ck.T, ca.DM(Qw[k - 1]) * y[:, k - 1])
                ex = ca.vertcat(Zs[:nx, k] - ca.DM(ocp.x_ref), ca.MX.zeros(nz - nx, 1))
                gz += ca.DM(Wxz) * ex
                parts.append(gz)
                idx += list(self.dz_idx[k - 1])
        g = _scatter(n, idx, ca.vertcat(*parts))
        gr_rows, gr_cols, gr_vals = [], [], []
        for k in range(1, N + 1):
            Ck = Cjac[:, (k - 1) * nz : k * nz]
            blk = -ca.mtimes(Ck.T, ca.diag(ca.DM(Qw[k - 1])))  # (nz, ny)
            for b in range(ny):
                for ri in self.dz_idx[k - 1]:
                    gr_rows.append(int(ri))
                    gr_cols.append(b)
            gr_vals.append(ca.vec(blk))
        Gr = ca.densify(_sparse_matrix(n, ny, gr_rows, gr_cols, gr_vals))
        # ---- dynamics rows: stage k gives ns rows, A_k x_k + B_k v_k − x_{k+1} = −a_k
        rows, cols, vals = [], [], []
        eye = np.eye(nu)
        b_parts = []
        for k in range(N):
            r0 = k * ns
            rz = list(range(r0, r0 + nz))
            ru = list(range(r0 + nz, r0 + ns))
            Ak = Ajac[:, k * nz : (k + 1) * nz]
            Bk = Bjac[:, k * nu : (k + 1) * nu]
            if k >= 1:
                put(rz, list(self.dz_idx[k - 1]), Ak)
            if k < Nc:
                v = [uoff[k] + i for i in range(nu)]
                put(rz, v, Bk)
                put(ru, v, eye)
            else:
                put(rz, s_idx[k], Bk)
                put(ru, s_idx[k], eye)
            nxt = list(self.dz_idx[k]) + s_idx[k + 1]
            rows.extend(rz + ru)  # −I on x_{k+1}: diagonal entries only (HPIPM's form)
            cols.extend(nxt)
            vals.append(ca.DM(-np.ones(ns)))
            b_parts += [-(zf[:, k] - Zs[:, k + 1]), ca.MX.zeros(nu, 1)]
        m_eq = N * ns
        self.m_eq = m_eq
        Aeq = _sparse_matrix(m_eq, n, rows, cols, vals)
        beq = ca.vertcat(*b_parts)
        A0 = ca.densify(Ajac[:, :nz])
        # ---- rate limits (rows of G, constant matrix) and bounds
        c = ocp.constraints
        m = s.steps_per_interval
        g_rows, g_cols, g_vals, h_parts, h_stage = [], [], [], [], []
        r_count = 0
        for j in range(s.n_constrained):
            scale = 1.0 if j == 0 else float(m)
            for i in range(nu):
                for bound, sign in ((c.du_max[i] * scale, 1.0), (c.du_min[i] * scale, -1.0)):
                    if not np.isfinite(bound):
                        continue
                    g_rows.append(r_count)
                    g_cols.append(uoff[j] + i)
                    g_vals.append(sign)
                    if j >= 1:
                        g_rows.append(r_count)
                        g_cols.append(s_idx[j][i])
                        g_vals.append(-sign)
                    h_parts.append(sign * bound - sign * d[i, j])
                    h_stage.append(j)
                    r_count += 1
        self.m_in = r_count
        self.G = sp.csc_matrix((g_vals, (g_rows, g_cols)), shape=(r_count, n))
        self.G.sort_indices()
        h = ca.vertcat(*h_parts) if h_parts else ca.MX.zeros(0, 1)
        lb_idx, ub_idx, lb_parts, ub_parts = [], [], [], []
        for j in range(s.n_constrained):
            for i in range(nu):
                if np.isfinite(c.u_min[i]):
                    lb_idx.append(uoff[j] + i)
                    lb_parts.append(c.u_min[i] - Us[i, j])
                if np.isfinite(c.u_max[i]):
                    ub_idx.append(uoff[j] + i)
                    ub_parts.append(c.u_max[i] - Us[i, j])
        sb = ocp.state_bounds
        if sb is not None:
            for k in range(1, N + 1):
                for i in range(nx):
                    if np.isfinite(sb.x_min[i]):
                        lb_idx.append(int(self.dz_idx[k - 1][i]))
                        lb_parts.append(sb.x_min[i] - Zs[i, k])
                    if np.isfinite(sb.x_max[i]):
                        ub_idx.append(int(self.dz_idx[k - 1][i]))
                        ub_parts.append(sb.x_max[i] - Zs[i, k])
        self.lb_idx, self.ub_idx = np.array(lb_idx, int), np.array(ub_idx, int)
        self.lb_template = np.full(n, -np.inf)
        self.ub_template = np.full(n, np.inf)
        lbv = ca.vertcat(*lb_parts) if lb_parts else ca.MX.zeros(0, 1)
        ubv = ca.vertcat(*ub_parts) if ub_parts else ca.MX.zeros(0, 1)
        # ---- one function, one packed output
        outs = [H.nz[:] if H.nnz() else ca.MX.zeros(0, 1), g, ca.vec(Gr.T),
                Aeq.nz[:], beq, ca.vec(A0), h, lbv, ubv]
        outs = [ca.densify(ca.vec(o)) for o in outs]
        sizes = np.array([o.numel() for o in outs])
        bounds = np.concatenate([[0], np.cumsum(sizes)])
        self._split = [slice(int(bounds[i]), int(bounds[i + 1])) for i in range(len(outs))]
        packed = ca.vertcat(*outs)
        fun = ca.Function("nmpc_structured_qp", [Zs, Us, up], [packed],
                          ["Z", "U", "u_prev"], ["qp"])
        self.prepare_fn = maybe_compile(fun, "nmpc_structured_qp", compile or s.compile)
        self._call = BufferedCall(self.prepare_fn, ((N + 1, nz), (Nc, nu), (nu,)))
        Hs, As = H.sparsity(), Aeq.sparsity()
        self.h_indptr = np.array(Hs.colind(), dtype=np.int32)
        self.h_indices = np.array(Hs.row(), dtype=np.int32)
        self.a_indptr = np.array(As.colind(), dtype=np.int32)
        self.a_indices = np.array(As.row(), dtype=np.int32)
        digest = hashlib.sha1()
        for arr in (self.h_indptr, self.h_indices, self.a_indptr, self.a_indices,
                    self.G.indptr, self.G.indices):
            digest.update(np.ascontiguousarray(arr).tobytes())
        eq_stage = np.repeat(np.arange(N), ns)
        self.stages = StageStructure(
            tuple(nxk), tuple(nuk), eq_stage, np.array(h_stage, dtype=int), convex=True,
            key=f"nmpc-{n}-{m_eq}-{r_count}-{digest.hexdigest()[:16]}",
        )

    def subproblem(self, Z: np.ndarray, U: np.ndarray, u_prev: np.ndarray) -> StructuredSubQP:
        """The structured QP linearised along ``(Z, U)`` (one call of :attr:`prepare_fn`)."""
        packed = self._call(Z, U, u_prev)[0]
        return StructuredSubQP(self, packed, Z, U)


def _sparse_matrix(nrow: int, ncol: int, rows: list[int], cols: list[int],
                   vals: list) -> ca.MX:
    """An MX matrix with exactly the given entries as structural nonzeros, in CSC order.

    ``vals`` are blocks vectorised column-major whose concatenation matches ``rows``/``cols``.
    """
    if not rows:
        return ca.MX(nrow, ncol)
    spat = ca.Sparsity.triplet(nrow, ncol, [int(r) for r in rows], [int(c) for c in cols])
    key = np.asarray(cols, dtype=np.int64) * nrow + np.asarray(rows, dtype=np.int64)
    if np.unique(key).size != key.size:
        raise ValueError("duplicate entries in a structured QP matrix")
    order = np.argsort(key, kind="stable")
    values = ca.vertcat(*vals)
    return ca.MX(spat, values[order.tolist()])


def _scatter(n: int, idx: list[int], values: ca.MX) -> ca.MX:
    """A dense length-n column with ``values`` at ``idx`` and zeros elsewhere."""
    if np.unique(idx).size != len(idx):
        raise ValueError("duplicate gradient entries")
    col = ca.MX(ca.Sparsity.triplet(n, 1, [int(i) for i in idx], [0] * len(idx)),
                values[np.argsort(np.asarray(idx), kind="stable").tolist()])
    return ca.densify(col)


__all__ = [
    "AUTO_MOVES_PER_STATE",
    "FormulationNotSupportedError",
    "QPForm",
    "StagePoint",
    "StructuredOCP",
    "StructuredSubQP",
    "auto_formulation",
    "choose_qp_form",
    "resolve_formulation",
    "structured_default_backend",
]
