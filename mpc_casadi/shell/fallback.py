"""When a solver answer is used, and what a controller does otherwise (every controller)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import one_of, positive_float, positive_int
from mpc_casadi.qp.problem import QPSolution

INVALID_INPUT_POLICIES = ("hold", "raise")
STUCK_POLICIES = ("flag", "skip")
STEP_SOURCES = ("qp", "shifted_plan", "hold")
_BUDGET_STATUSES = (SolverStatus.MAX_ITER, SolverStatus.TIME_LIMIT)
DEFAULT_SOLVE_TIME_PERIODS = 5.0
"""Default per-solve wall-clock budget in control periods (0.5 s at 10 Hz)."""
DEFAULT_PLAUSIBLE_MAGNITUDE = 1e6
"""Default plausibility range ±1e6 (output units) of measurements and set-points."""
#: Statuses not retried cold: verified properties of the QP (retrying cannot change them) and
#: TIME_LIMIT (the step's time is already spent).
NO_RETRY_STATUSES = frozenset(
    {
        SolverStatus.TIME_LIMIT,
        SolverStatus.PRIMAL_INFEASIBLE,
        SolverStatus.DUAL_INFEASIBLE,
        SolverStatus.NONCONVEX,
        SolverStatus.INVALID_INPUT,
    }
)


_all = np.logical_and.reduce  # .all() without the method's Python wrapper


@dataclass(frozen=True)
class FallbackSettings:
    """When a QP answer is used, and what happens otherwise.

    A solution is accepted when its status is in ``accept`` and the toolkit's own primal residual
    is at most ``max_primal_residual·(1 + ‖h‖∞)``. Otherwise the controller applies the previous
    plan shifted by one move, and when there is none left it holds the last input. Whatever the
    source, the applied input is finally clamped to the hard amplitude and rate limits.

    Derived defaults: ``max_innovation``, ``output_min``/``output_max`` and
    ``setpoint_valid_min``/``setpoint_valid_max`` left at None are derived from the model's
    scale and the input limits by the rule of :mod:`mpc_casadi.shell.defaults` (gate = the
    output change the full input span makes in 50 periods; ranges = the operating point ± the
    change it makes in 1000 periods), falling back to the earlier constants (1e3, ±1e6) where
    it cannot be derived. A controller's resolved values are in its ``screening`` attribute.

    ``stuck_after``, ``on_stuck_sensor``: a stuck-sensor detector
    (:class:`~mpc_casadi.shell.stuck.StuckSensorDetector`): an output whose reading is
    bit-for-bit identical ``stuck_after`` steps in a row while the inputs move is flagged in the
    step record (``stuck_sensor``) and counted (:attr:`StepCounters.stuck_sensor`);
    ``on_stuck_sensor="skip"`` also treats such a reading as invalid (the estimator predicts
    open-loop), ``"flag"`` (the default) only flags it. ``stuck_after=0`` disables the detector.

    ``max_innovation``: a plausibility gate (in output units) — a measurement whose distance from
    the observer's prediction exceeds it on any output (a corrupted sensor word, a spike) is
    treated like a NaN measurement. ``inf`` disables the gate. The observer is initialised once
    ``init_samples`` consecutive finite measurements agree with each other within the gate (a
    power-up glitch cannot become the estimate); until then the controller holds.
    Re-acquisition: after ``reacquire_after`` consecutive gated samples that agree with each
    other (each within the gate of the one before), the measurement is believed and the observer
    is re-initialised on it (a real jump, not a spike).

    ``setpoint_min``, ``setpoint_max``: per-output safety range of the set-point (e.g. the
    vehicle's maximum depth demand); a finite set-point outside it is clipped into it.

    ``output_min``, ``output_max``: plausibility range of each measured output; a finite reading
    outside it (a corrupted word such as 1e300) is treated exactly like a NaN — it never reaches
    the observer, the innovation gate or the re-acquisition rule. ``setpoint_valid_min``,
    ``setpoint_valid_max``: the same for the set-point (an implausible set-point is replaced by
    the last valid one, before any clipping into ``setpoint_min``/``setpoint_max``). The defaults
    (None) are derived from the model (see above); where that is impossible they are
    ±:data:`DEFAULT_PLAUSIBLE_MAGNITUDE` (1e6 output units), which only excludes values no
    physical output reaches while keeping every QP vector below about 1e12·‖Φ‖ — far from the
    magnitudes (1e300) that stall or break the QP backends; a vehicle preset sets its real
    ranges (e.g. :data:`mpc_casadi.delphin2.presets.ONBOARD_FALLBACK`).

    ``cold_retry``: when the QP answer is not accepted and is not a verified property of the
    problem (a certified infeasibility, non-convexity, invalid input) nor a time-out, the
    backend is reset —
    :meth:`QPBackend.reset_warm_start`, a fresh workspace where the library needs it — and the
    same QP is solved once more before falling back (counted in :attr:`StepCounters.cold_retries`
    and the step record's ``cold_retry``).

    ``solve_time_periods``: every solve gets a wall-clock limit of this many control periods
    ``dt`` (:meth:`QPBackend.set_time_limit`): the library's own limit where it has one (set a
    margin below it, :func:`mpc_casadi.qp.backend.native_margin`), otherwise a worker process
    killed before the limit (:mod:`mpc_casadi.qp.guard`);
    :func:`mpc_casadi.qp.solvers.backend_info` says which, ``bound``. ``0`` disables it. The
    default, :data:`DEFAULT_SOLVE_TIME_PERIODS` = 5 periods (0.5 s at 10 Hz), ends the measured
    stalls (26–163 s on absurd data) within the step's budget; the whole solve call, kill and
    status included, returns within it (worst measured in experiments/bounded_solves). A
    time-out is not retried. The nonlinear controller bounds every backend the same way (one
    guard worker serves all its per-step QPs), its SQP iterations share one step budget of this
    many periods and IPOPT gets it as ``max_wall_time``; the general OCP (nonlinear costs or
    constraints, scenario trees), which builds its own QPs, is not bounded yet.
    ``on_invalid_input``: what a NaN/infinite measurement or set-point does — ``"hold"`` (the
    default: a bad measurement is skipped by the observer, which predicts open-loop; a bad
    set-point is replaced by the last valid one; both are flagged in the step record) or
    ``"raise"`` (a :class:`ValidationError`). A wrong shape always raises
    :class:`DimensionError`.

    ``partial_measurements``: multi-rate sensors. False (the default): a NaN in any output makes
    the whole measurement invalid. True: NaN in some outputs means "no sample of these outputs
    this period"; the observer corrects with the available outputs only
    (:meth:`AugmentedObserver.gain_for`) and the innovation gate is applied to each available
    output (a partial measurement failing it is skipped; re-acquisition and initialisation
    need complete measurements). Infinite entries, or NaN in every output, stay invalid.
    """

    accept: tuple[str, ...] = ("solved", "solved_inaccurate", "max_iter")
    max_primal_residual: float = 1e-2
    on_invalid_input: str = "hold"
    max_innovation: Any = None
    reacquire_after: int = 10
    init_samples: int = 1
    setpoint_min: Any = -np.inf
    setpoint_max: Any = np.inf
    partial_measurements: bool = False
    output_min: Any = None
    output_max: Any = None
    setpoint_valid_min: Any = None
    setpoint_valid_max: Any = None
    cold_retry: bool = True
    solve_time_periods: float = DEFAULT_SOLVE_TIME_PERIODS
    stuck_after: int = 5
    on_stuck_sensor: str = "flag"

    def __post_init__(self) -> None:
        allowed = [s.value for s in SolverStatus]
        if isinstance(self.accept, str) or not isinstance(self.accept, (tuple, list)):
            raise ValidationError(
                f"accept must be a tuple of status names from {allowed}, got {self.accept!r}"
            )
        object.__setattr__(self, "accept", tuple(self.accept))
        for s in self.accept:
            one_of(s, "accepted status", allowed)
        positive_int(self.reacquire_after, "reacquire_after")
        positive_int(self.init_samples, "init_samples")
        for lo_name, hi_name in (
            ("setpoint_min", "setpoint_max"),
            ("output_min", "output_max"),
            ("setpoint_valid_min", "setpoint_valid_max"),
        ):
            lo_value, hi_value = getattr(self, lo_name), getattr(self, hi_name)
            if lo_value is None and hi_value is None:
                continue
            if lo_value is None or hi_value is None:
                raise ValidationError(
                    f"{lo_name} and {hi_name} must both be given or both be None (derived), "
                    f"got {lo_value!r} and {hi_value!r}"
                )
            _check_range(lo_value, hi_value, lo_name, hi_name)
        positive_int(self.stuck_after, "stuck_after", minimum=0)
        if self.stuck_after == 1:
            raise ValidationError("stuck_after must be 0 (off) or ≥ 2 identical readings, got 1")
        one_of(self.on_stuck_sensor, "on_stuck_sensor", STUCK_POLICIES)
        if not isinstance(self.cold_retry, (bool, np.bool_)):
            raise ValidationError(
                f"cold_retry must be one of [True, False], got {self.cold_retry!r}"
            )
        positive_float(self.solve_time_periods, "solve_time_periods", allow_zero=True)
        try:
            gate = np.atleast_1d(np.asarray(
                1.0 if self.max_innovation is None else self.max_innovation, dtype=float
            ))
        except (TypeError, ValueError):
            gate = np.array([np.nan])
        if gate.ndim != 1 or not np.all(gate > 0):
            raise ValidationError(
                f"max_innovation must be > 0, a scalar or one value per output (inf disables the "
                f"gate), got {self.max_innovation!r}"
            )
        if not float(self.max_primal_residual) > 0:  # inf allowed: accept any violation
            raise ValidationError(
                f"max_primal_residual must be > 0 (inf: any), got {self.max_primal_residual!r}"
            )
        one_of(self.on_invalid_input, "on_invalid_input", INVALID_INPUT_POLICIES)
        if not isinstance(self.partial_measurements, (bool, np.bool_)):
            raise ValidationError(
                f"partial_measurements must be True or False, got {self.partial_measurements!r}"
            )

    @classmethod
    def onboard(cls) -> FallbackSettings:
        """What the Delphin2 software did: use whatever Hildreth returns, then clip."""
        return cls(accept=("solved", "solved_inaccurate", "max_iter"), max_primal_residual=np.inf)

    def accepts(self, sol: QPSolution) -> bool:
        """The acceptance rule shared by every controller (see the class notes).

        A NaN or infinite primal residual is never accepted, not even with
        ``max_primal_residual=inf`` (an impossible row must not pass as ``inf ≤ inf``).
        """
        if sol.status.value not in self.accept or not _all(np.isfinite(sol.x), axis=None):
            return False
        primal = sol.residuals.primal
        if primal != primal or primal == np.inf:
            return False
        return primal <= self.max_primal_residual * sol.info.get("h_scale", 1.0)


def _check_range(lo_value: Any, hi_value: Any, lo_name: str, hi_name: str) -> None:
    """Raise unless ``lo_value ≤ hi_value`` elementwise (numbers or one per output, no NaN)."""
    try:
        lo = np.atleast_1d(np.asarray(lo_value, dtype=float))
        hi = np.atleast_1d(np.asarray(hi_value, dtype=float))
        ordered = bool(np.all(lo <= hi)) and not np.any(np.isnan(lo) | np.isnan(hi))
    except (TypeError, ValueError):
        ordered = False
    if not ordered:
        raise ValidationError(
            f"{lo_name} must be ≤ {hi_name} (numbers or one per output), got "
            f"{lo_value!r} and {hi_value!r}"
        )


def _per_output(value: Any, name: str, ny: int) -> np.ndarray:
    """A fallback setting as one value per output (a scalar is repeated)."""
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    if arr.shape[0] == 1:
        return np.full(ny, arr[0])
    if arr.shape != (ny,):
        raise DimensionError(
            f"{name} must be a scalar or have {ny} entries (one per output), got {arr.shape[0]}"
        )
    return arr.copy()
