"""The condensed QP of a step (integration, sensitivities, condensing) as one CasADi function."""

from __future__ import annotations

import casadi as ca
import numpy as np

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.casadi_compile import maybe_compile
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.nmpc.transcription import Linearization, MultipleShootingOCP, SubQP

#: Relative agreement with :meth:`MultipleShootingOCP.condensed` required by the self-check.
SELF_CHECK_RTOL = 1e-9

#: With the MX graph, the generated-C condensing is used up to
#: ``Nc·nu ≤ COMPILED_MAX_MOVES_PER_STATE·(nz + nu)``. Measured (Delphin2 RTI, nz + nu = 10,
#: CPU per step against the numpy condensing): Nc = 8, 0.8× at N = 50 and 0.7× at N = 200;
#: Nc = N = 50, 1.2×; Nc = N = 200, 4.3× (the dense products of the generated code grow with
#: (Nc·nu)² per interval).
COMPILED_MAX_MOVES_PER_STATE = 2.0


def compiled_condensing_pays(ocp: MultipleShootingOCP) -> bool:
    """Whether the generated-C condensing was measured faster than numpy for this size.

    Always with the interval graph (:func:`condensing_graph`); measured (Delphin2, N = 50,
    the preparation alone, CPU median of 300 calls): Nc = 8, 0.10 ms against 0.42–0.44 ms
    for the compiled linearisation and the numpy condensing (MX graph 0.24 ms); Nc = 16,
    0.16–0.19 against 0.45–0.50 ms (MX graph 0.43–0.46 ms). With the MX graph up to
    :data:`COMPILED_MAX_MOVES_PER_STATE`.
    """
    if condensing_graph(ocp) == "interval":
        return True
    return ocp.n_du <= COMPILED_MAX_MOVES_PER_STATE * (ocp.nz + ocp.nu)


#: The two constructions of the condensed-QP function (:func:`condensing_graph` chooses).
GRAPHS = ("interval", "mx")

#: The interval graph is used up to ``Nc·nu ≤ INTERVAL_MAX_MOVES`` moves. Its per-interval SX
#: function holds the rank-``ny`` Hessian update unrolled (``nU²/2`` scalar products), so its
#: code and gcc time grow with ``nU²``. Measured (Delphin2, N = 50, nz = 8, nu = 2, ny = 2; the
#: function alone in a C loop, gcc -O3; experiments/nmpc_codegen/condensing_bench.py): nU = 16,
#: 58–82 µs against 185–229 µs for the MX graph, 10–30 s of gcc; nU = 100, 957 against
#: 1 966 µs but 27 min of gcc (loaded machine) and 1 MB of text.
INTERVAL_MAX_MOVES = 32


def _on_sx(fun: ca.Function) -> bool:
    """Whether ``fun`` evaluates on SX symbols.

    CasADi 3.8 embeds the functions it cannot expand (linear solvers, callbacks) as call nodes
    of the SX graph, so this holds for every model tried; it guards CasADi builds without.
    """
    try:
        fun(*(ca.SX.sym(f"a{j}", fun.sparsity_in(j)) for j in range(fun.n_in())))
    except RuntimeError:
        return False
    return True


def condensing_graph(ocp: MultipleShootingOCP) -> str:
    """The construction :class:`CasadiCondensing` uses for ``ocp`` (documented size rule).

    ``"interval"`` (:func:`interval_graph`) when ``Nc·nu ≤`` :data:`INTERVAL_MAX_MOVES` and
    the interval and output Jacobians evaluate on SX symbols; ``"mx"`` (:func:`mx_graph`)
    otherwise.
    """
    if ocp.n_du <= INTERVAL_MAX_MOVES and _on_sx(ocp.step_jac) and _on_sx(ocp.dyn.output_jac_p):
        return "interval"
    return "mx"


def _packed_head(H: ca.SX | ca.MX, q0: ca.SX | ca.MX, Qz: ca.SX | ca.MX,
                 Qr: ca.SX | ca.MX) -> list:
    return [ca.densify(o) for o in (ca.vec(H), q0, ca.vec(Qz), ca.vec(Qr))]


def _input_terms(ocp: MultipleShootingOCP, u: ca.SX | ca.MX, up: ca.SX | ca.MX,
                 sym: type) -> tuple:
    """The input-cost gradient ``gu`` and the input rows' right-hand side ``h`` (symbolic)."""
    nU, Nc, nu = ocp.n_du, ocp.Nc, ocp.nu
    du = ca.mtimes(ca.DM(ocp.D), u) - ca.vertcat(up, sym.zeros(nU - nu, 1))
    gu = ca.mtimes(ca.DM(ocp.D).T, ca.DM(ocp.Rbar) * du)
    gu += ca.DM(ocp.Wubar) * (u - ca.DM(np.tile(ocp.u_ref, Nc)))
    if ocp.G_in.shape[0]:
        h = ca.DM(ocp.h0_in) + ca.mtimes(ca.DM(ocp.Gam_in), up) - ca.mtimes(
            ca.DM(ocp.G_in), u)
    else:
        h = sym.zeros(0, 1)
    return gu, ca.densify(h)


def mx_graph(ocp: MultipleShootingOCP) -> ca.Function:
    """The condensed QP as one MX graph over the stacked blocks (CasADi's sparse products).

    The interval Jacobians of all N intervals in one mapped call, then the recursion
    ``W_{i+1} = A_i W_i + E_i`` and the output and Hessian products as MX ``mtimes`` on the
    structural sparsity of ``W`` (its zero columns of moves not yet applied). Inputs
    ``(Z, U, u_prev)``, one packed output (see :class:`CasadiCondensing`).
    """
    N, Nc, nz, nu, ny, nx = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx
    nU = ocp.n_du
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
    gu, h = _input_terms(ocp, u, up, ca.MX)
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
    outs = [*_packed_head(H, q0, Qz, Qr), *(ca.densify(ca.vec(w)) for w in Ws), h]
    return ca.Function("nmpc_condensed_qp", [Zs, Us, up], [ca.vertcat(*outs)],
                       ["Z", "U", "u_prev"], ["qp"])


def interval_graph(ocp: MultipleShootingOCP) -> ca.Function:
    """The condensed QP as N calls of one per-interval SX function and one SX tail.

    The interval function maps the running sums ``(W_i, H, [Qz | q0], Qr)`` and interval
    ``i``'s data ``(Z_i, Z_{i+1}, U_j, e_j, Q_i)`` to ``W_{i+1} = A_i W_i + E_i`` and the sums
    with node ``i+1``'s terms added: ``Φ_iᵀ Q_i Φ_i`` (upper triangle), ``Φ_iᵀ Q_i [C_i Ψ_i |
    e_i]`` and ``-Φ_iᵀ Q_i``, plus the state-weight terms when ``state_weight > 0``
    (``Φ_i = C_i Γ_i``). Its Jacobians ``A_i, B_i, C_i`` are SX expressions, so their
    structural zeros and ones (constant disturbance states, outputs that are states) drop
    out of the products; the move of interval ``i`` enters as the one-hot column ``e_j``
    (``B_i`` placed by ``kron(e_jᵀ, B_i)``), so one function serves every interval. The tail
    mirrors the triangle, adds the input terms and the input rows' right-hand side. The
    generated C is a loop of N calls of small straight-line code (no sparse products).
    Inputs and packed output as :func:`mx_graph`.
    """
    N, Nc, nz, nu, ny, nx = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx
    nU = ocp.n_du
    ncol, nW, ntri = nU + nz + 1, nz * (nU + nz + 1), nU * (nU + 1) // 2
    nR = nU * (nz + 1)
    nacc = ntri + nR + nU * ny
    iu = np.triu_indices(nU)
    # -- one interval: W_i, sums -> W_{i+1}, sums + node i+1's terms ---------------------------
    Wv, acc = ca.SX.sym("W", nW), ca.SX.sym("acc", nacc)
    zi, zn, uj = ca.SX.sym("z", nz), ca.SX.sym("z_next", nz), ca.SX.sym("u", nu)
    sel, qw = ca.SX.sym("e_move", Nc), ca.SX.sym("q", ny)
    zf, A, B = ocp.step_jac(zi, uj, ca.SX(0, 1))
    y, C = ocp.dyn.output_jac_p(zn, ca.SX(0, 1))
    E = ca.horzcat(ca.kron(sel.T, B), ca.SX.zeros(nz, nz), zf - zn)
    Wn = ca.mtimes(A, ca.reshape(Wv, nz, ncol)) + E
    CW = ca.mtimes(C, Wn)
    Phi = CW[:, :nU]
    PhiQ = ca.mtimes(ca.diag(qw), Phi)
    Hn = ca.mtimes(PhiQ.T, Phi)
    Rn = ca.mtimes(PhiQ.T, ca.horzcat(CW[:, nU : nU + nz], y + CW[:, -1]))
    if np.any(ocp.Wx > 0):
        Gx = Wn[:nx, :]
        GxW = ca.mtimes(ca.diag(ca.DM(ocp.Wx)), Gx[:, :nU])
        Hn += ca.mtimes(GxW.T, Gx[:, :nU])
        ex = zn[:nx] + Gx[:, -1] - ca.DM(ocp.x_ref)
        Rn += ca.mtimes(GxW.T, ca.horzcat(Gx[:, nU : nU + nz], ex))
    tri = ca.vertcat(*[Hn[int(r), int(c)] for r, c in zip(*iu, strict=True)])
    acc_n = ca.vertcat(acc[:ntri] + tri, acc[ntri : ntri + nR] + ca.vec(Rn),
                       acc[ntri + nR :] - ca.vec(PhiQ.T))
    step = ca.Function("nmpc_cond_interval", [Wv, acc, zi, zn, uj, sel, qw],
                       [ca.densify(ca.vec(Wn)), ca.densify(acc_n)],
                       ["W", "acc", "z", "z_next", "u", "e_move", "q"], ["W_next", "acc_next"])
    # -- the tail: mirror H, input terms, input rows ------------------------------------------
    a_s, u_s, up_s = ca.SX.sym("acc", nacc), ca.SX.sym("U", nU), ca.SX.sym("u_prev", nu)
    Ht = ca.SX.zeros(nU, nU)
    for k, (r, c) in enumerate(zip(*iu, strict=True)):
        Ht[int(r), int(c)] = a_s[k]
        Ht[int(c), int(r)] = a_s[k]
    R = ca.reshape(a_s[ntri : ntri + nR], nU, nz + 1)
    gu, h = _input_terms(ocp, u_s, up_s, ca.SX)
    head = _packed_head(Ht + ca.DM(ocp.Hu), R[:, nz] + gu, R[:, :nz],
                        ca.reshape(a_s[ntri + nR :], nU, ny))
    tail = ca.Function("nmpc_cond_tail", [a_s, u_s, up_s], [ca.vertcat(*head), h])
    # -- N calls -----------------------------------------------------------------------------
    Zs, Us, up = ca.MX.sym("Z", nz, N + 1), ca.MX.sym("U", nu, Nc), ca.MX.sym("u_prev", nu)
    W0 = np.zeros((nz, ncol))
    W0[:, nU : nU + nz] = np.eye(nz)
    W, a = ca.MX(ca.DM(W0.reshape(-1, order="F"))), ca.MX(ca.DM.zeros(nacc))
    moves = np.eye(Nc)
    Ws = []
    for i in range(N):
        j = int(ocp.cidx[i])
        W, a = step(W, a, Zs[:, i], Zs[:, i + 1], Us[:, j], ca.DM(moves[:, j]),
                    ca.DM(ocp.Qw[i]))
        Ws.append(W)
    head_v, h_v = tail(a, ca.vec(Us), up)
    return ca.Function("nmpc_condensed_qp", [Zs, Us, up], [ca.vertcat(head_v, *Ws, h_v)],
                       ["Z", "U", "u_prev"], ["qp"])


def condensed_qp_function(ocp: MultipleShootingOCP, graph: str | None = None) -> ca.Function:
    """The uncompiled ``nmpc_condensed_qp`` function ``(Z, U, u_prev) -> qp`` of ``ocp``.

    ``graph``: ``"interval"`` or ``"mx"``; None: :func:`condensing_graph`'s choice. The packed
    layout is described in :class:`CasadiCondensing`; the generated C step emits this function.
    """
    graph = condensing_graph(ocp) if graph is None else graph
    if graph not in GRAPHS:
        raise ValidationError(f"graph must be one of {GRAPHS}, got {graph!r}")
    return interval_graph(ocp) if graph == "interval" else mx_graph(ocp)


class CasadiCondensing:
    """:meth:`MultipleShootingOCP.condensed` for OCPs without state bounds or soft constraints.

    One CasADi function maps ``(Z, U, u_prev)`` to the condensed QP, packed in one column:
    ``vec(H)``, ``q0``, ``vec(Qz)``, ``vec(Qr)``, ``vec(W_1) … vec(W_N)`` (``W_i = [Γ_i | Ψ_i |
    c_i]``, ``nz × (Nc·nu + nz + 1)``) and the input rows' right-hand side ``h0``
    (``compile=True``: generated C). Two constructions compute the same numbers
    (:func:`condensing_graph` chooses by size, ``graph=`` overrides): :func:`interval_graph`,
    N calls of one per-interval SX function, and :func:`mx_graph`, one MX graph with sparse
    products. The numpy loop of the reference implementation becomes a fixed CasADi function;
    the generated C step (:mod:`mpc_casadi.codegen.nmpc_generator`) emits the same function.

    Use :meth:`build`, which returns None when the OCP has features this function does not
    model, or when the function does not reproduce the reference on a test point (then the
    controller keeps the numpy condensing: a feature added to the reference is never
    silently dropped).

    The controller uses it with ``NMPCSettings(compile=True)`` only (in CasADi's virtual
    machine it was measured slower than numpy).
    """

    def __init__(self, ocp: MultipleShootingOCP, compile: bool = False,
                 graph: str | None = None) -> None:
        self.ocp = ocp
        N, Nc, nz, nu, ny = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny
        nU = ocp.n_du
        #: ``"interval"`` or ``"mx"`` (:func:`condensing_graph`)
        self.graph = condensing_graph(ocp) if graph is None else graph
        fun = condensed_qp_function(ocp, self.graph)
        sizes = [nU * nU, nU, nU * nz, nU * ny, N * nz * (nU + nz + 1), int(ocp.G_in.shape[0])]
        if sum(sizes) != int(fun.size1_out(0)):
            raise DimensionError("the condensed QP function's packed output has an unexpected "
                                 f"size {fun.size1_out(0)} (expected {sum(sizes)})")
        bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
        self._split = [slice(bounds[i], bounds[i + 1]) for i in range(len(sizes))]
        self.prepare_fn = maybe_compile(fun, "nmpc_condensed_qp", compile or ocp.settings.compile)
        self._call = BufferedCall(self.prepare_fn, ((N + 1, nz), (Nc, nu), (nu,)))
        self._ncol = nU + nz + 1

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
    "GRAPHS",
    "INTERVAL_MAX_MOVES",
    "SELF_CHECK_RTOL",
    "CasadiCondensing",
    "compiled_condensing_pays",
    "condensed_qp_function",
    "condensing_graph",
    "interval_graph",
    "mx_graph",
]
