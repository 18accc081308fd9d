"""ProxQP backend (proxsuite dense): init once, update vectors, warm start, duality-gap check."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import proxsuite

from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import positive_float, positive_int
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.qp.solvers._common import box_vectors, check_bool, has_box, map_status

_pq = proxsuite.proxqp
_O = _pq.QPSolverOutput

#: Every native ProxQP status and its toolkit status.
STATUS_MAP: dict[object, SolverStatus] = {
    _O.PROXQP_SOLVED: SolverStatus.SOLVED,
    _O.PROXQP_MAX_ITER_REACHED: SolverStatus.MAX_ITER,
    _O.PROXQP_PRIMAL_INFEASIBLE: SolverStatus.PRIMAL_INFEASIBLE,
    # only with primal_infeasibility_solving: the problem is infeasible, x is the closest point
    _O.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: SolverStatus.PRIMAL_INFEASIBLE,
    _O.PROXQP_DUAL_INFEASIBLE: SolverStatus.DUAL_INFEASIBLE,
    _O.PROXQP_NOT_RUN: SolverStatus.UNKNOWN,
}

_BIG = 1e20  # stand-in for an infinite bound (ProxQP's dense API wants finite vectors)


@dataclass(frozen=True)
class ProxQPSettings:
    """Settings of :class:`ProxQPBackend`.

    Attributes
    ----------
    eps_abs, eps_rel
        Termination tolerances (ProxQP's default eps_abs is 1e-5; tightened here).
    eps_duality_gap_abs, eps_duality_gap_rel
        Duality-gap tolerances, used because ``check_duality_gap`` is on.
    check_duality_gap
        Also require a small duality gap before reporting solved.
    max_iter
        Outer iteration cap.
    warm_start
        Use ``WARM_START_WITH_PREVIOUS_RESULT`` after a solve that returned an iterate.
    verbose
        Print ProxQP's log.

    """

    eps_abs: float = 1e-7
    eps_rel: float = 0.0
    eps_duality_gap_abs: float = 1e-7
    eps_duality_gap_rel: float = 0.0
    check_duality_gap: bool = True
    max_iter: int = 10000
    warm_start: bool = True
    verbose: bool = False

    def __post_init__(self) -> None:
        positive_float(self.eps_abs, "eps_abs")
        for name in ("eps_rel", "eps_duality_gap_abs", "eps_duality_gap_rel"):
            positive_float(getattr(self, name), name, allow_zero=True)
        positive_int(self.max_iter, "max_iter")
        for name in ("check_duality_gap", "warm_start", "verbose"):
            check_bool(getattr(self, name), name)


def _clip(v: np.ndarray) -> np.ndarray:
    return np.clip(v, -_BIG, _BIG)


class ProxQPBackend(QPBackend):
    """ProxQP dense: Ax = b, l ≤ Cx ≤ u with C = G (l = −inf) and native box constraints.

    Duals: y for A, z for G, z_box from ProxQP's box multipliers (positive at an active upper
    bound, as in qpsolvers). Native statuses map through :data:`STATUS_MAP`.
    """

    name: ClassVar[str] = "proxqp"
    install_hint: ClassVar[str] = "pip install proxsuite"
    settings_type: ClassVar[type] = ProxQPSettings
    # proxsuite has no wall-clock limit (max_iter × max_iter_in inner iterations: 150 s measured
    # on a 2-variable QP with q = 1e140): the default "process" guard bounds it
    rebuild_on_reset: ClassVar[bool] = True  # proximal parameters survive NO_INITIAL_GUESS

    def _vectors(self) -> dict[str, np.ndarray | None]:
        p = self.problem
        out: dict[str, np.ndarray | None] = {"g": p.q, "b": p.b}
        if p.G is not None:
            out["l"] = np.full(p.m_ineq, -_BIG)
            out["u"] = _clip(p.h)
        if self._box:
            lb, ub = box_vectors(p)
            out["l_box"], out["u_box"] = _clip(lb), _clip(ub)
        return out

    def _setup(self) -> None:
        p = self.problem
        s = self.settings
        self._box = has_box(p)
        self._qp = _pq.dense.QP(p.n, p.m_eq, p.m_ineq, self._box)
        st = self._qp.settings
        st.eps_abs = s.eps_abs
        st.eps_rel = s.eps_rel
        st.check_duality_gap = s.check_duality_gap
        st.eps_duality_gap_abs = s.eps_duality_gap_abs
        st.eps_duality_gap_rel = s.eps_duality_gap_rel
        st.max_iter = s.max_iter
        st.verbose = s.verbose
        st.compute_timings = True
        self._qp.init(H=p.P, A=p.A, C=p.G, **self._vectors())
        self._used = False

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        del changed
        self._qp.update(**self._vectors())

    def _solve(self) -> QPSolution:
        p = self.problem
        if self.settings.warm_start and self._warm is not None:
            # already set after the previous solve (below), before the update of this one
            self._qp.settings.initial_guess = _pq.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        else:
            if self._used:
                # cold start on a used workspace: NO_INITIAL_GUESS keeps stale proximal
                # parameters (seen ending in MAX_ITER) and an explicit zero WARM_START with box
                # constraints crashes proxsuite 0.8.0, so rebuild the workspace instead
                self._setup()
            self._qp.settings.initial_guess = _pq.InitialGuess.NO_INITIAL_GUESS
        self._qp.solve()
        self._used = True
        res = self._qp.results
        status = map_status(STATUS_MAP, res.info.status)
        x = np.array(res.x, dtype=float)
        z_all = np.array(res.z, dtype=float)
        y = np.array(res.y, dtype=float) if p.m_eq else None
        z = z_all[: p.m_ineq] if p.G is not None else None
        z_box = z_all[p.m_ineq :] if self._box else None
        if status.has_iterate:
            self._warm = {"x": x}
            if self.settings.warm_start:
                # proxsuite's update() under NO_INITIAL_GUESS clears the previous result and
                # the proximal parameters; the warm start set after such an update then starts
                # from that cleared state: 1524 inner iterations (1.7-6.4 s) instead of 5
                # (0.02 s) on the sparse Delphin2 QP at eps 1e-10. Set it before the update.
                self._qp.settings.initial_guess = (
                    _pq.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
                )
        else:
            x = np.full(p.n, np.nan)
        return QPSolution(
            x=x, z=z, y=y, z_box=z_box, status=status, backend=self.name,
            native_status=str(res.info.status.name), iterations=int(res.info.iter_ext),
            info={"native_solve_time": float(res.info.solve_time) * 1e-6,
                  "duality_gap": float(res.info.duality_gap)},
        )
