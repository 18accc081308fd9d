"""Frozen copy of mpc_casadi/qp/solvers/hpipm_.py at 0855a81 (before the speed work)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import casadi as ca
import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import one_of, positive_float, positive_int
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.qp.solvers._common import box_vectors, map_status
from mpc_casadi.qp.staged import StagedQP

HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")

#: HPIPM's return flags (``stats()["return_status"]``) and the toolkit's statuses.
STATUS_MAP: dict[int, SolverStatus] = {
    0: SolverStatus.SOLVED,
    1: SolverStatus.MAX_ITER,
    2: SolverStatus.NUMERICAL_ERROR,  # minimum step length
    3: SolverStatus.NUMERICAL_ERROR,  # NaN in the computations
    4: SolverStatus.PRIMAL_INFEASIBLE,  # inconsistent equality constraints
}


@dataclass(frozen=True)
class HpipmSettings:
    """Settings of :class:`HpipmBackend`.

    Attributes
    ----------
    mode
        HPIPM's preset (``"speed_abs"``, ``"speed"``, ``"balance"``, ``"robust"``).
    iter_max
        Interior-point iteration cap.
    tol
        HPIPM's stationarity, equality and inequality tolerances.
    comp_tol
        HPIPM's complementarity tolerance. Measured on 60 Delphin2 RTI QPs (N = 25–50): all
        four at 1e-10, 1 answer failed the toolkit's duality-gap test; all at 1e-12, 2 stopped
        at the iteration cap; (1e-12, 1e-11) solved all 60 in 6.2 iterations on average.
    inf
        What an infinite bound becomes inside HPIPM (the plugin bounds every variable). With
        CasADi's 1e8, and with 1e6, HPIPM met its complementarity tolerance on none of the
        Delphin2 NMPC QPs tried (iteration cap every time); with 1e4 it solved them in 4–7
        iterations. An answer that reaches this artificial bound fails the toolkit's residual
        check (a multiplier on a bound the problem does not have): it is never passed off as
        solved. Scale the problem (or raise ``inf``) if a variable can exceed it.

    """

    mode: str = "balance"
    iter_max: int = 60
    tol: float = 1e-12
    comp_tol: float = 1e-11
    inf: float = 1e4

    def __post_init__(self) -> None:
        one_of(self.mode, "mode", HPIPM_MODES)
        positive_int(self.iter_max, "iter_max")
        positive_float(self.tol, "tol")
        positive_float(self.comp_tol, "comp_tol")
        positive_float(self.inf, "inf")

    def conic_options(self, nx: list[int], nu: list[int], ng: list[int]) -> dict[str, Any]:
        """The ``ca.conic`` options for these stages."""
        t = self.tol
        return {
            "N": len(nx) - 1, "nx": nx, "nu": nu, "ng": ng, "inf": self.inf,
            "error_on_fail": False,
            "hpipm": {"mode": self.mode, "iter_max": self.iter_max, "res_g_max": t,
                      "res_b_max": t, "res_d_max": t, "res_m_max": self.comp_tol},
        }


#: Built conic Functions and row permutations per (pattern key, settings): the NMPC builds a
#: new backend every step for the same pattern; the plugin's set-up is done once.
_WORKSPACES: dict[tuple[str, HpipmSettings], tuple[Any, ...]] = {}


class HpipmBackend(QPBackend):
    """HPIPM on a :class:`~mpc_casadi.qp.staged.StagedQP` through ``ca.conic("hpipm")``.

    The constraint rows are reordered into HPIPM's stage order (dynamics rows of stage k, then
    the rows of G of stage k), ``Gx ≤ h`` becomes ``−inf ≤ Gx ≤ h`` and ``Ax = b`` two equal
    bounds; the multipliers are mapped back (CasADi's: positive at an active upper bound, so
    ``z``, ``y`` and ``z_box`` follow qpsolvers' convention). Not in
    :func:`~mpc_casadi.qp.solvers.available_backends` (it needs the stages); listed by
    :func:`~mpc_casadi.qp.solvers.structured_backends`.
    """

    name: ClassVar[str] = "hpipm"
    install_hint: ClassVar[str] = "pip install casadi (the wheel ships the hpipm plugin)"
    settings_type: ClassVar[type] = HpipmSettings
    accepts_sparse: ClassVar[bool] = True

    def _setup(self) -> None:
        p = self.problem
        st = getattr(p, "stages", None)
        if not isinstance(p, StagedQP) or st is None:
            raise ValidationError(
                "backend 'hpipm' needs a stage-structured QP (mpc_casadi.qp.staged.StagedQP)"
            )
        cache_key = (st.key, self.settings) if st.key else None
        ws = _WORKSPACES.get(cache_key) if cache_key is not None else None
        if ws is None or not _same_pattern(ws[-1], p):
            ws = self._workspace(p, st)
            if cache_key is not None:
                _WORKSPACES[cache_key] = ws
        self._solver, self._perm, self._inv, self._src, self._call, _ = ws

    def _workspace(self, p: StagedQP, st: Any) -> tuple[Any, ...]:
        n = p.n
        m_eq, m_in = p.m_eq, p.m_ineq
        A = sp.csc_matrix(p.A) if p.A is not None else sp.csc_matrix((0, n))
        G = sp.csc_matrix(p.G) if p.G is not None else sp.csc_matrix((0, n))
        eq_stage = np.asarray(st.eq_stage, dtype=int)
        in_stage = np.asarray(st.ineq_stage, dtype=int)
        # rows of [A; G] in HPIPM's order: stage by stage, dynamics rows first
        order = []
        for k in range(st.N + 1):
            order.extend(np.flatnonzero(eq_stage == k).tolist())
            order.extend((m_eq + np.flatnonzero(in_stage == k)).tolist())
        perm = np.array(order, dtype=int)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(perm.size)
        # where each nonzero of the permuted matrix comes from in [A.data, G.data]
        A.sort_indices()
        G.sort_indices()
        tA = sp.csc_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr),
                           shape=A.shape)
        tG = sp.csc_matrix((np.arange(A.nnz + 1, A.nnz + G.nnz + 1, dtype=float), G.indices,
                            G.indptr), shape=G.shape)
        tagged = sp.vstack([tA, tG], format="csc")
        Mp = sp.csc_matrix(tagged[perm])
        Mp.sort_indices()
        src = Mp.data.astype(int) - 1
        P = sp.csc_matrix(p.P)
        P.sort_indices()
        h_sp = ca.Sparsity(n, n, P.indptr.tolist(), P.indices.tolist())
        a_sp = ca.Sparsity(m_eq + m_in, n, Mp.indptr.tolist(), Mp.indices.tolist())
        opts = self.settings.conic_options(list(st.nx), list(st.nu), st.ng())
        solver = ca.conic("hpipm_qp", "hpipm", {"h": h_sp, "a": a_sp}, opts)
        return solver, perm, inv, src, _BufferCall(solver), _pattern(p)

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        del changed  # the vectors are passed at every call

    def _solve(self) -> QPSolution:
        p = self.problem
        n = p.n
        P = p.P if sp.issparse(p.P) else sp.csc_matrix(p.P)
        parts = [M.data if sp.issparse(M) else sp.csc_matrix(M).data
                 for M in (p.A, p.G) if M is not None]
        a_data = np.concatenate(parts)[self._src] if parts else np.zeros(0)
        lo = np.concatenate([p.b if p.A is not None else np.zeros(0),
                             np.full(p.m_ineq, -np.inf)])[self._perm]
        up = np.concatenate([p.b if p.A is not None else np.zeros(0),
                             p.h if p.G is not None else np.zeros(0)])[self._perm]
        lb, ub = box_vectors(p)
        x, lam, lam_x = self._call(h=P.data, g=p.q, a=a_data, lba=lo, uba=up, lbx=lb, ubx=ub)
        stats = self._call.stats()
        native = stats.get("return_status")
        status = map_status(STATUS_MAP, native)
        lam = lam[self._inv]
        if not (status.has_iterate and np.all(np.isfinite(x))):
            x = np.full(n, np.nan)
        m_eq = p.m_eq
        info: dict[str, Any] = {}
        if stats.get("t_wall_solver"):
            info["native_solve_time"] = float(stats["t_wall_solver"])
        return QPSolution(
            x=x, z=lam[m_eq:] if p.G is not None else None,
            y=lam[:m_eq] if p.A is not None else None,
            z_box=lam_x if p.lb is not None or p.ub is not None else None,
            status=status, backend=self.name, native_status=str(native),
            iterations=max(int(stats.get("iter_count", 0)), 0), info=info,
        )


class _BufferCall:
    """The conic Function called through ``Function.buffer`` on preallocated nonzero arrays.

    Building CasADi matrices from numpy arrays for every call cost more than HPIPM's own solve
    (measured 2.5 ms of 3.9 ms at N = 50, Nc = N); a buffer reads the arrays in place. A buffer
    is made per call: evaluated a second time, the same buffer returned the first call's
    solution for new data (CasADi 3.8.2, measured), a fresh one costs about 0.15 ms.
    """

    def __init__(self, fun: ca.Function) -> None:
        self.fun = fun
        self.args = {fun.name_in(i): np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())}
        self.outs = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        self._out = {fun.name_out(i): i for i in range(fun.n_out())}
        self._buf: Any = None

    def __call__(self, **values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        fun = self.fun
        for name, val in values.items():
            np.copyto(self.args[name], val)
        buf, evaluate = fun.buffer()
        for i in range(fun.n_in()):
            buf.set_arg(i, memoryview(self.args[fun.name_in(i)]))
        for i, arr in enumerate(self.outs):
            buf.set_res(i, memoryview(arr))
        evaluate()
        self._buf = buf
        o = self._out
        return (self.outs[o["x"]].copy(), self.outs[o["lam_a"]].copy(),
                self.outs[o["lam_x"]].copy())

    def stats(self) -> dict[str, Any]:
        """The statistics of the last call (return status, iterations, times)."""
        return dict(self._buf.stats()) if self._buf is not None else {}


def _pattern(p: StagedQP) -> tuple[np.ndarray, ...]:
    """The CSC index arrays of P, A and G (what a cached workspace was built for)."""
    out = []
    for M in (p.P, p.A, p.G):
        if M is None:
            out += [np.zeros(0, int), np.zeros(0, int)]
        else:
            C = M if sp.issparse(M) else sp.csc_matrix(M)
            out += [C.indptr, C.indices]
    return tuple(out)


def _same_pattern(cached: tuple[np.ndarray, ...], p: StagedQP) -> bool:
    return all(np.array_equal(a, b) for a, b in zip(cached, _pattern(p), strict=True))


def hpipm_available() -> bool:
    """Whether CasADi's ``hpipm`` conic plugin loads here."""
    try:
        return bool(ca.has_conic("hpipm"))
    except RuntimeError:
        return False


__all__ = ["STATUS_MAP", "HpipmBackend", "HpipmSettings", "hpipm_available"]
