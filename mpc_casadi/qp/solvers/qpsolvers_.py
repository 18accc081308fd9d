"""Generic backend over ``qpsolvers.solve_problem``: one registered class per installed solver."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import qpsolvers

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.qp.solvers._common import check_bool, map_status
from mpc_casadi.qp.solvers.osqp_ import STATUS_MAP as OSQP_STATUS_MAP
from mpc_casadi.qp.solvers.proxqp_ import STATUS_MAP as PROXQP_STATUS_MAP

_SOLVED, _INACC = SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE
_PINF, _DINF = SolverStatus.PRIMAL_INFEASIBLE, SolverStatus.DUAL_INFEASIBLE

#: Clarabel's SolverStatus names (``extras["status"]``) and their toolkit status.
CLARABEL_STATUS_MAP: dict[str, SolverStatus] = {
    "Solved": _SOLVED,
    "AlmostSolved": _INACC,
    "PrimalInfeasible": _PINF,
    "AlmostPrimalInfeasible": _PINF,
    "DualInfeasible": _DINF,
    "AlmostDualInfeasible": _DINF,
    "MaxIterations": SolverStatus.MAX_ITER,
    "MaxTime": SolverStatus.TIME_LIMIT,
    "NumericalError": SolverStatus.NUMERICAL_ERROR,
    "InsufficientProgress": SolverStatus.NUMERICAL_ERROR,
    "CallbackTerminated": SolverStatus.UNKNOWN,
    "Unsolved": SolverStatus.UNKNOWN,
}

#: PIQP's Status names (``extras["info"].status``) and their toolkit status.
PIQP_STATUS_MAP: dict[str, SolverStatus] = {
    "PIQP_SOLVED": _SOLVED,
    "PIQP_MAX_ITER_REACHED": SolverStatus.MAX_ITER,
    "PIQP_PRIMAL_INFEASIBLE": _PINF,
    "PIQP_DUAL_INFEASIBLE": _DINF,
    "PIQP_NUMERICS": SolverStatus.NUMERICAL_ERROR,
    "PIQP_UNSOLVED": SolverStatus.UNKNOWN,
    "PIQP_INVALID_SETTINGS": SolverStatus.INVALID_INPUT,
}

#: DAQP's exit flags and their toolkit status (1 optimal, 2 soft optimal, -1 infeasible,
#: -2 cycling, -3 unbounded, -4 iteration limit, -5 nonconvex, -6 overdetermined initial set).
DAQP_STATUS_MAP: dict[int, SolverStatus] = {
    1: _SOLVED,
    2: _INACC,
    -1: _PINF,
    -2: SolverStatus.NUMERICAL_ERROR,
    -3: _DINF,
    -4: SolverStatus.MAX_ITER,
    -5: SolverStatus.NONCONVEX,
    -6: SolverStatus.NUMERICAL_ERROR,
    -7: SolverStatus.TIME_LIMIT,
}


def daqp_exitflag(problem: Any, options: Mapping[str, Any]) -> int:
    """DAQP's exit flag on a qpsolvers ``Problem``, which ``qpsolvers.solve_problem`` drops.

    The problem is passed to ``daqp.solve`` in qpsolvers' own layout: simple bounds first, then
    the rows of G, then those of A as equalities (sense 5).
    """
    import daqp

    H, f, G, h, A, b, lb, ub = problem.unpack_as_dense()
    n = f.size
    nb = n if lb is not None or ub is not None else 0
    rows = [M for M in (G, A) if M is not None]
    upper = [np.full(nb, 1e30) if ub is None else ub] if nb else []
    lower = [np.full(nb, -1e30) if lb is None else lb] if nb else []
    for M, hi, lo in ((G, h, None), (A, b, b)):
        if M is not None:
            upper.append(hi)
            lower.append(np.full(M.shape[0], -1e30) if lo is None else lo)
    sense = np.zeros(sum(v.size for v in upper), dtype=np.intc)
    if A is not None:
        sense[sense.size - A.shape[0] :] = 5
    _, _, exitflag, _ = daqp.solve(
        H, f, np.vstack(rows) if rows else np.zeros((0, n)),
        np.concatenate(upper) if upper else np.zeros(0),
        np.concatenate(lower) if lower else np.zeros(0),
        sense, **dict(options),
    )
    return int(exitflag)


@dataclass(frozen=True)
class QpsolversSettings:
    """Settings of a ``qpsolvers:<solver>`` backend.

    Attributes
    ----------
    options
        Keyword arguments forwarded to ``qpsolvers.solve_problem`` (the solver's own settings,
        e.g. ``{"eps_abs": 1e-8}`` for osqp); their names are checked by the solver, not here.
    warm_start
        Pass the previous x as ``initvals`` (only some solvers use it).
    verbose
        Let the solver print.

    """

    options: Mapping[str, Any] = field(default_factory=dict)
    warm_start: bool = False
    verbose: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.options, Mapping) or not all(
            isinstance(k, str) for k in self.options
        ):
            raise ValidationError(
                f"options must be a mapping of solver option names to values, got {self.options!r}"
            )
        check_bool(self.warm_start, "warm_start")
        check_bool(self.verbose, "verbose")


#: Solvers reached through qpsolvers that take a wall-clock limit, and its keyword (seconds).
#: The others (proxqp, piqp, quadprog, ...) are bounded by the toolkit's process guard.
TIME_LIMIT_KEYWORDS: dict[str, str] = {
    "osqp": "time_limit", "clarabel": "time_limit", "daqp": "time_limit",
}


def _native_status(
    solver: str, sol: Any, messages: list[str], options: Mapping[str, Any] | None = None
) -> tuple[SolverStatus, str]:
    """Map what qpsolvers exposes of a solver's outcome onto SolverStatus.

    Table (by solver): clarabel ``extras["status"]`` → :data:`CLARABEL_STATUS_MAP`; osqp
    ``extras["info"].status_val`` → OSQP's table; piqp ``extras["info"].status`` →
    :data:`PIQP_STATUS_MAP`; proxqp ``extras["info"].status`` → ProxQP's table; quadprog: found →
    SOLVED, not found without a warning → PRIMAL_INFEASIBLE (qpsolvers swallows only quadprog's
    "constraints are inconsistent, no solution" silently), with a warning → NUMERICAL_ERROR;
    daqp: found → SOLVED, else its exit flag (which qpsolvers drops; :func:`daqp_exitflag`
    solves once more to read it) → :data:`DAQP_STATUS_MAP`; any other solver: found → SOLVED,
    else UNKNOWN.
    """
    extras = sol.extras or {}
    info = extras.get("info")
    if solver == "clarabel" and "status" in extras:
        name = str(extras["status"])
        return map_status(CLARABEL_STATUS_MAP, name), name
    if solver == "osqp" and info is not None:
        return map_status(OSQP_STATUS_MAP, int(info.status_val)), str(info.status)
    if solver == "piqp" and info is not None:
        name = getattr(info.status, "name", str(info.status))
        return map_status(PIQP_STATUS_MAP, name), name
    if solver == "proxqp" and info is not None:
        return map_status(PROXQP_STATUS_MAP, info.status), str(info.status.name)
    if sol.found:
        return _SOLVED, "found"
    if solver == "daqp":
        try:
            flag = daqp_exitflag(sol.problem, options or {})
        except Exception as exc:  # the flag is a diagnosis: failing to read it is not an error
            return SolverStatus.UNKNOWN, f"not found (exit flag unreadable: {exc})"
        return map_status(DAQP_STATUS_MAP, flag), f"exitflag {flag}"
    if solver == "quadprog":
        if messages:
            return SolverStatus.NUMERICAL_ERROR, "; ".join(messages)
        return _PINF, "constraints are inconsistent, no solution"
    return SolverStatus.UNKNOWN, "not found (" + ("; ".join(messages) or "no reason given") + ")"


def _native_time(solver: str, sol: Any) -> float | None:
    """Solve time reported by the solver itself (seconds), where qpsolvers exposes it."""
    extras = sol.extras or {}
    info = extras.get("info")
    if solver == "clarabel" and "solve_time" in extras:
        return float(extras["solve_time"])
    if solver == "osqp" and info is not None:
        return float(info.solve_time + info.polish_time)
    if solver == "piqp" and info is not None:
        return float(info.run_time)
    if solver == "proxqp" and info is not None:
        return float(info.solve_time) * 1e-6
    if "solve_time" in extras:  # e.g. daqp versions that pass its info through
        return float(extras["solve_time"])
    return None


class QpsolversBackend(QPBackend):
    """Re-solve through ``qpsolvers.solve_problem(problem.to_qpsolvers(), solver)`` each time.

    There is no in-place update: every solve rebuilds the solver's problem. Subclasses are made
    by :func:`make_qpsolvers_backend`, one per entry of ``qpsolvers.available_solvers``.
    """

    solver: ClassVar[str] = ""
    settings_type: ClassVar[type] = QpsolversSettings

    @classmethod
    def worker_spec(cls) -> tuple[str, str, Any]:
        """Rebuilt in a worker by :func:`make_qpsolvers_backend` (the class is made at run time)."""
        return __name__, "make_qpsolvers_backend", cls.solver

    def _setup(self) -> None:
        pass

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        del changed

    def _solve(self) -> QPSolution:
        p = self.problem
        s = self.settings
        initvals = self._warm["x"] if s.warm_start and self._warm is not None else None
        options = dict(s.options)
        if self.native_time_limit is not None and self.solver in TIME_LIMIT_KEYWORDS:
            options.setdefault(TIME_LIMIT_KEYWORDS[self.solver], self.native_time_limit)
        if self.solver == "daqp" and not s.verbose:  # dense: densified at construction
            return self._solve_daqp(initvals, options)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                sol = qpsolvers.solve_problem(
                    _without_empty_blocks(p), solver=self.solver, initvals=initvals,
                    verbose=s.verbose, **options,
                )
            except qpsolvers.ProblemError as exc:
                return QPSolution(
                    x=np.full(p.n, np.nan), status=SolverStatus.INVALID_INPUT,
                    backend=self.name, native_status=f"ProblemError: {exc}",
                )
        messages = [
            str(w.message) for w in caught
            if not str(w.message).startswith(("Converted ", "The default value of raise_error"))
        ]
        status, native = _native_status(self.solver, sol, messages, options)
        x = sol.x if sol.x is not None and status.has_iterate else np.full(p.n, np.nan)
        x = np.asarray(x, dtype=float)
        if status.has_iterate:
            self._warm = {"x": x.copy()}

        def dual(v: Any, present: bool) -> np.ndarray | None:
            return np.asarray(v, dtype=float) if present and v is not None and len(v) else None

        info: dict[str, Any] = {}
        native_time = _native_time(self.solver, sol)
        if native_time is not None:
            info["native_solve_time"] = native_time
        iters = getattr((sol.extras or {}).get("info"), "iter", 0)
        return QPSolution(
            x=x, z=dual(sol.z, p.G is not None), y=dual(sol.y, p.A is not None),
            z_box=dual(sol.z_box, p.lb is not None or p.ub is not None), status=status,
            backend=self.name, native_status=native, iterations=int(iters or 0), info=info,
        )


    def _solve_daqp(self, initvals: np.ndarray | None, options: dict[str, Any]) -> QPSolution:
        """DAQP's answer as ``qpsolvers.solve_problem`` gives it, by the direct native call.

        :func:`mpc_casadi.qp.solvers.daqp_.solve_dense_once` passes DAQP the arrays qpsolvers
        would (same layout, same options), so x and the multipliers are the same; the exit
        flag comes with the answer (no second solve to read it, :func:`daqp_exitflag`) and so
        does the iteration count. Status: found (flag > 0) → SOLVED, else
        :data:`DAQP_STATUS_MAP`.
        """
        from mpc_casadi.qp.solvers.daqp_ import solve_dense_once

        p = self.problem
        x, flag, lam, ms, mG, info = solve_dense_once(
            p.P, p.q, p.G, p.h, p.A, p.b, p.lb, p.ub, initvals, **options
        )
        if flag > 0:
            status, native = _SOLVED, "found"
            x = np.asarray(x, dtype=float)
            self._warm = {"x": x.copy()}
            z = lam[ms : ms + mG] if p.G is not None and mG else None
            y = lam[ms + mG :] if p.A is not None and p.m_eq else None
            z_box = lam[:ms] if ms else None
        else:
            status = map_status(DAQP_STATUS_MAP, flag)
            native = f"exitflag {flag}"
            x = np.full(p.n, np.nan)
            z = y = z_box = None
        return QPSolution(
            x=x, z=z, y=y, z_box=z_box, status=status, backend=self.name,
            native_status=native, iterations=int(info.get("iterations", 0)),
            info={"native_solve_time": float(info.get("solve_time", 0.0))},
        )


def _without_empty_blocks(p: Any) -> Any:
    """``p.to_qpsolvers()`` with a zero-row G or A dropped.

    Quadprog indexes past an empty block ("IndexError: Out of bounds on buffer access" on a
    valid QP); no solver needs the empty rows.
    """
    G, h = (p.G, p.h) if p.m_ineq else (None, None)
    A, b = (p.A, p.b) if p.m_eq else (None, None)
    return qpsolvers.Problem(p.P, p.q, G, h, A, b, p.lb, p.ub)


def _bound_kind(solver: str) -> str:
    """"time" for a solver with a native limit, else "process" (the toolkit's guard)."""
    return "time" if solver in TIME_LIMIT_KEYWORDS else "process"


#: qpsolvers solvers that take scipy.sparse matrices natively (the others get dense copies).
SPARSE_SOLVERS = frozenset({"clarabel", "osqp", "piqp", "proxqp", "scs", "highs", "qpalm"})


def make_qpsolvers_backend(solver: str) -> type[QpsolversBackend]:
    """Create the backend class registered as ``qpsolvers:<solver>``."""
    return type(
        f"Qpsolvers_{solver}_Backend",
        (QpsolversBackend,),
        {
            "name": f"qpsolvers:{solver}",
            "solver": solver,
            "bound_kind": _bound_kind(solver),
            "accepts_sparse": solver in SPARSE_SOLVERS,
            "install_hint": f"pip install qpsolvers {solver}",
            "__doc__": f"``{solver}`` through qpsolvers (see :class:`QpsolversBackend`).",
            "__module__": __name__,
        },
    )
