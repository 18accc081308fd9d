"""Settings of the moving horizon estimator: window, solver, arrival-cost update, acceptance."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import one_of, positive_float, positive_int

MHE_SOLVERS = ("sqp", "rti", "ipopt")
ARRIVAL_UPDATES = ("ekf", "smoothed", "fixed")


@dataclass(frozen=True)
class MHESettings:
    """Frozen, self-validating settings of the moving horizon estimator.

    Parameters
    ----------
    window
        Number of transitions in the window: the last ``window + 1`` measurements and the
        ``window`` inputs between them (a growing window until that many have arrived).
    solver
        ``"sqp"`` (Gauss–Newton SQP through the QP layer until the step is below ``tol``),
        ``"rti"`` (one Gauss–Newton QP per step from the shifted last solution) or ``"ipopt"``
        (CasADi ``nlpsol``).
    arrival_update
        How the prior (z̄, P) of the first node is moved when the window slides by one sample:
        ``"ekf"`` — one extended-Kalman-filter step from the old prior (correction with the
        measurement leaving the window, prediction with its input, linearised at the prior);
        on a linear model this is the Kalman filter's own recursion, so the MHE equals the KF.
        ``"smoothed"`` — mean: the last solution's estimate of the new first node; covariance:
        the same EKF Riccati step linearised at the last solution's estimate of the leaving node.
        ``"fixed"`` — mean as ``"smoothed"``, covariance kept at P0.
    max_iter
        SQP iterations (``"sqp"``) or IPOPT iterations (``"ipopt"``) per step.
    tol
        SQP: stop when the largest step entry is below it. IPOPT: its ``tol``.
    backend, backend_settings
        QP backend for ``"sqp"``/``"rti"`` (None: the first installed of
        ``qpsolvers:daqp``, ``proxqp``, ``daqp``, ``osqp``, ``hildreth``).
    accept
        QP statuses whose answer may be used (after the toolkit's residual check).
    max_primal_residual
        A QP answer is used only when the toolkit's primal residual is at most
        ``max_primal_residual · (1 + ‖h‖∞)``.
    ipopt_options
        Extra options passed to ``nlpsol`` (e.g. ``{"ipopt.linear_solver": "ma27"}``).

    """

    window: int = 10
    solver: str = "sqp"
    arrival_update: str = "ekf"
    max_iter: int = 20
    tol: float = 1e-8
    backend: str | None = None
    backend_settings: Any = None
    accept: tuple[str, ...] = ("solved", "solved_inaccurate")
    max_primal_residual: float = 1e-6
    ipopt_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        positive_int(self.window, "window", minimum=0)
        one_of(self.solver, "solver", MHE_SOLVERS)
        one_of(self.arrival_update, "arrival_update", ARRIVAL_UPDATES)
        positive_int(self.max_iter, "max_iter")
        positive_float(self.tol, "tol")
        positive_float(self.max_primal_residual, "max_primal_residual")
        if isinstance(self.accept, str) or not isinstance(self.accept, (tuple, list)):
            raise ValidationError(f"accept must be a tuple of status names, got {self.accept!r}")
        object.__setattr__(self, "accept", tuple(self.accept))
        allowed = [st.value for st in SolverStatus]
        for st in self.accept:
            one_of(st, "accepted status", allowed)
        if self.backend is not None and not isinstance(self.backend, str):
            raise ValidationError(f"backend must be a name or None, got {self.backend!r}")
        if not isinstance(self.ipopt_options, dict):
            raise ValidationError(
                f"ipopt_options must be a dict, got {type(self.ipopt_options).__name__}"
            )


__all__ = ["ARRIVAL_UPDATES", "MHE_SOLVERS", "MHESettings"]
