"""OSQP backend (osqp ≥ 1.0 Python API): set up once, update q/l/u, warm start each solve."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import osqp
import scipy.sparse as sp

from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import one_of, positive_float, positive_int
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPProblem, QPSolution
from mpc_casadi.qp.solvers._common import Stacked, check_bool, map_status, stack, stacked_bounds

_S = osqp.SolverStatus

#: Every native OSQP status and its toolkit status.
STATUS_MAP: dict[int, SolverStatus] = {
    int(_S.OSQP_SOLVED): SolverStatus.SOLVED,
    int(_S.OSQP_SOLVED_INACCURATE): SolverStatus.SOLVED_INACCURATE,
    int(_S.OSQP_MAX_ITER_REACHED): SolverStatus.MAX_ITER,
    int(_S.OSQP_PRIMAL_INFEASIBLE): SolverStatus.PRIMAL_INFEASIBLE,
    int(_S.OSQP_PRIMAL_INFEASIBLE_INACCURATE): SolverStatus.PRIMAL_INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE): SolverStatus.DUAL_INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE_INACCURATE): SolverStatus.DUAL_INFEASIBLE,
    int(_S.OSQP_TIME_LIMIT_REACHED): SolverStatus.TIME_LIMIT,
    int(_S.OSQP_NON_CVX): SolverStatus.NONCONVEX,
    int(_S.OSQP_SIGINT): SolverStatus.UNKNOWN,
    int(_S.OSQP_UNSOLVED): SolverStatus.UNKNOWN,
}


@dataclass(frozen=True)
class OSQPSettings:
    """Settings of :class:`OSQPBackend`.

    OSQP's own defaults (eps_abs = eps_rel = 1e-3, no polishing, 4000 iterations) are loose for
    cross-validation; these defaults are tight: 1e-6 tolerances with solution polishing on, so a
    successful polish gives an active-set-exact answer.

    Attributes
    ----------
    eps_abs, eps_rel
        Absolute and relative termination tolerances.
    eps_prim_inf, eps_dual_inf
        Infeasibility certificate tolerances.
    max_iter
        ADMM iteration cap.
    polishing
        Run OSQP's solution polishing after ADMM when the ADMM solution has an active constraint
        (without one there is nothing to polish; see :func:`solve_polishing_when_active`).
    polish_refine_iter
        Iterative refinement steps of the polish.
    scaling
        Ruiz equilibration iterations (0 disables scaling).
    rho
        Initial ADMM step size (OSQP's default 0.1); with ``adaptive_rho=False`` it stays fixed,
        which is what OSQP's embedded code generation (mode 1) runs with.
    adaptive_rho
        Adapt the ADMM step size.
    time_limit
        Seconds per solve (0 means none).
    warm_start
        Start from the previous solution (x, y) after a solve that returned an iterate.
    algebra
        OSQP linear algebra backend, one of :func:`osqp.algebras_available`.
    verbose
        Print OSQP's log.

    """

    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    eps_prim_inf: float = 1e-6
    eps_dual_inf: float = 1e-6
    max_iter: int = 20000
    polishing: bool = True
    polish_refine_iter: int = 5
    scaling: int = 10
    rho: float = 0.1
    adaptive_rho: bool = True
    time_limit: float = 0.0
    warm_start: bool = True
    algebra: str = "builtin"
    verbose: bool = False

    def __post_init__(self) -> None:
        for name in ("eps_abs", "eps_rel"):
            positive_float(getattr(self, name), name, allow_zero=True)
        for name in ("eps_prim_inf", "eps_dual_inf"):
            positive_float(getattr(self, name), name)
        positive_int(self.max_iter, "max_iter")
        positive_int(self.polish_refine_iter, "polish_refine_iter", minimum=0)
        positive_int(self.scaling, "scaling", minimum=0)
        positive_float(self.time_limit, "time_limit", allow_zero=True)
        positive_float(self.rho, "rho")
        for name in ("polishing", "adaptive_rho", "warm_start", "verbose"):
            check_bool(getattr(self, name), name)
        one_of(self.algebra, "algebra", osqp.algebras_available())

    def native(self) -> dict[str, object]:
        """Return the keyword arguments of ``OSQP.setup``."""
        out = {
            k: getattr(self, k)
            for k in (
                "eps_abs", "eps_rel", "eps_prim_inf", "eps_dual_inf", "max_iter", "polishing",
                "polish_refine_iter", "scaling", "rho", "adaptive_rho", "verbose",
            )
        }
        out["warm_starting"] = True
        out["polishing"] = False  # switched on per solve by solve_polishing_when_active
        if self.time_limit > 0:
            out["time_limit"] = self.time_limit
        return out


class OSQPBackend(QPBackend):
    """OSQP on the stacked form l ≤ [G; A; I] x ≤ u (box rows only when bounds exist).

    P is passed as a sparse upper triangle. :meth:`update` pushes q, l, u into the existing
    workspace (no new factorisation). The stacked dual y is split back into z (rows of G), y
    (rows of A) and z_box (positive where an upper bound is active), qpsolvers' convention.
    Native statuses map through :data:`STATUS_MAP`.
    """

    name: ClassVar[str] = "osqp"
    install_hint: ClassVar[str] = "pip install osqp"
    settings_type: ClassVar[type] = OSQPSettings
    bound_kind: ClassVar[str] = "time"
    rebuild_on_reset: ClassVar[bool] = True  # adaptive rho and the factorisation it implies
    accepts_sparse: ClassVar[bool] = True

    def _apply_time_limit(self, seconds: float) -> None:
        """OSQP's native ``time_limit`` (the settings' own limit wins when it is shorter)."""
        own = self.settings.time_limit
        self._solver.update_settings(time_limit=min(seconds, own) if own > 0 else seconds)

    def _setup(self) -> None:
        p = self.problem
        self._stacked = stack(p)
        self._solver = osqp.OSQP(algebra=self.settings.algebra)
        self._solver.setup(
            P=sp.triu(sp.csc_matrix(p.P), format="csc"),
            q=p.q,
            A=sp.csc_matrix(self._stacked.C),
            l=self._stacked.lo,
            u=self._stacked.up,
            **self.settings.native(),
        )

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        kwargs: dict[str, np.ndarray] = {}
        if "q" in changed:
            kwargs["q"] = self.problem.q
        if changed.keys() - {"q"} and self._stacked.C.shape[0]:
            kwargs["l"], kwargs["u"] = stacked_bounds(self.problem, self._stacked)
        if kwargs:
            self._solver.update(**kwargs)

    def _solve(self) -> QPSolution:
        m = self._stacked.C.shape[0]
        if self.settings.warm_start and self._warm is not None:
            self._solver.warm_start(x=self._warm["x"], y=self._warm["y"])
        else:
            self._solver.warm_start(x=np.zeros(self.problem.n), y=np.zeros(m))
        res, iters, native_time = solve_polishing_when_active(
            self._solver, self._stacked, self.problem, self.settings.polishing
        )
        info = res.info
        status = map_status(STATUS_MAP, int(info.status_val))
        x = np.array(res.x, dtype=float)
        y_all = np.array(res.y, dtype=float)
        if status.has_iterate and np.all(np.isfinite(x)):
            self._warm = {"x": x.copy(), "y": y_all.copy()}
        if not status.has_iterate:
            x = np.full(self.problem.n, np.nan)
        z, y, z_box = self._stacked.split(y_all)
        certificate: object = None
        if status is SolverStatus.PRIMAL_INFEASIBLE:
            certificate = self._stacked.split(np.array(res.prim_inf_cert, dtype=float))
        elif status is SolverStatus.DUAL_INFEASIBLE:
            certificate = np.array(res.dual_inf_cert, dtype=float)
        return QPSolution(
            x=x, z=z, y=y, z_box=z_box, status=status, backend=self.name,
            native_status=str(info.status), iterations=iters,
            info={
                "native_solve_time": native_time,
                "status_polish": int(info.status_polish),
                "certificate": certificate,
                "prim_inf_cert": np.array(res.prim_inf_cert, dtype=float)
                if status is SolverStatus.PRIMAL_INFEASIBLE else None,
                "dual_inf_cert": np.array(res.dual_inf_cert, dtype=float)
                if status is SolverStatus.DUAL_INFEASIBLE else None,
            },
        )


def solve_polishing_when_active(
    solver: osqp.OSQP, stacked: Stacked, problem: QPProblem, polishing: bool
) -> tuple[Any, int, float]:
    """Solve, polishing only when the ADMM solution has an active row.

    OSQP 1.x prints "Polishing not needed - no active set detected at optimal point" on every
    polished solve without an active constraint, whatever ``verbose`` says (osqp/osqp#785), so the
    workspace is set up with polishing off. When OSQP's own active-set test (row j is active if
    z_j − l_j < −y_j or u_j − z_j < y_j, z = C x) finds an active row, polishing is switched on for
    one re-solve warm started at the ADMM solution (it stops at its first termination check and
    polishes). Returns the result, the total iteration count and OSQP's total solve time.
    """
    res = solver.solve(raise_error=False)
    iters = int(res.info.iter)
    seconds = float(res.info.solve_time)
    if not polishing or int(res.info.status_val) != int(_S.OSQP_SOLVED) or not stacked.C.shape[0]:
        return res, iters, seconds
    lo, up = stacked_bounds(problem, stacked)
    x, y = np.asarray(res.x, dtype=float), np.asarray(res.y, dtype=float)
    z = stacked.C @ x
    if not np.any((z - lo < -y) | (up - z < y)):
        return res, iters, seconds
    solver.update_settings(polishing=True)
    solver.warm_start(x=x, y=y)
    try:
        res = solver.solve(raise_error=False)
    finally:
        solver.update_settings(polishing=False)
    iters += int(res.info.iter)
    seconds += float(res.info.solve_time + res.info.polish_time)
    return res, iters, seconds
