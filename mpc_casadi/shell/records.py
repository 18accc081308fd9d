"""What happened in one controller step, and the running counts (shared by every controller)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mpc_casadi.core.status import SolverStatus

DEFAULT_LOG_SIZE = 100_000
"""Records kept by ``record=True`` (about 2.8 hours at 10 Hz)."""


@dataclass
class StepRecord:
    """What happened in one controller step."""

    u: np.ndarray
    du_applied: np.ndarray
    du_solver: np.ndarray
    x_hat: np.ndarray
    status: SolverStatus
    iterations: int
    source: str
    solve_time: float
    step_time: float
    primal_residual: float
    measurement_ok: bool = True
    setpoint_ok: bool = True
    budget_overrun: bool = False
    """The QP solve used up its iteration or time budget (status MAX_ITER or TIME_LIMIT)."""
    cold_retry: bool = False
    stuck_sensor: bool = False
    """An output repeated its reading while the inputs moved (``FallbackSettings.stuck_after``)."""


@dataclass
class StepCounters:
    """Running counts of how each step's input was obtained."""

    qp: int = 0
    shifted_plan: int = 0
    hold: int = 0
    invalid_measurement: int = 0
    invalid_setpoint: int = 0
    invalid_disturbance: int = 0
    partial_measurement: int = 0
    reacquired: int = 0
    cold_retries: int = 0
    stuck_sensor: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
