"""The one solver status enum shared by every QP backend."""

from __future__ import annotations

from enum import Enum


class SolverStatus(str, Enum):
    """Outcome of a QP solve, common to all backends.

    Every backend maps each of its native statuses onto one of these values. ``SOLVED`` is only
    reported when the toolkit's own residual check passed at the requested tolerance.
    """

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    MAX_ITER = "max_iter"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    NONCONVEX = "nonconvex"
    NUMERICAL_ERROR = "numerical_error"
    TIME_LIMIT = "time_limit"
    INVALID_INPUT = "invalid_input"
    UNKNOWN = "unknown"

    @property
    def is_solved(self) -> bool:
        """Return True only for a verified optimal solution."""
        return self is SolverStatus.SOLVED

    @property
    def has_iterate(self) -> bool:
        """Return True when the backend returned a (possibly inaccurate) primal point."""
        return self in (SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE, SolverStatus.MAX_ITER)


#: IPOPT's ``return_status`` strings mapped to :class:`SolverStatus` (any other: ``UNKNOWN``).
IPOPT_STATUS = {
    "Solve_Succeeded": SolverStatus.SOLVED,
    "Solved_To_Acceptable_Level": SolverStatus.SOLVED_INACCURATE,
    "Maximum_Iterations_Exceeded": SolverStatus.MAX_ITER,
    "Maximum_CpuTime_Exceeded": SolverStatus.TIME_LIMIT,
    "Maximum_WallTime_Exceeded": SolverStatus.TIME_LIMIT,
    "Infeasible_Problem_Detected": SolverStatus.PRIMAL_INFEASIBLE,
    "Diverging_Iterates": SolverStatus.DUAL_INFEASIBLE,
    # a NaN or inf in the NLP's functions or derivatives at an iterate (e.g. outside the
    # model's domain), and the failures of its step computation: no trustworthy point
    "Invalid_Number_Detected": SolverStatus.NUMERICAL_ERROR,
    "Error_In_Step_Computation": SolverStatus.NUMERICAL_ERROR,
    "Restoration_Failed": SolverStatus.NUMERICAL_ERROR,
    "Search_Direction_Becomes_Too_Small": SolverStatus.NUMERICAL_ERROR,
}
