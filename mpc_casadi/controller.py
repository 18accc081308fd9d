"""The MPC controller: measurement and set-point in, applied input out, with a fallback ladder."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .constraints import InputConstraints, OutputConstraints, SoftOutputConstraints
from .disturbance import augment_disturbance, disturbance_matrix
from .errors import DimensionError, ValidationError
from .formulation import Formulation, build_formulation
from .linear import LinearModel, as_linear_model
from .model import Model
from .observer import AugmentedObserver
from .qp import QPSolution
from .settings import MPCSettings
from .status import SolverStatus
from .validation import as_vector, one_of, positive_float, positive_int, to_float_array

INVALID_INPUT_POLICIES = ("hold", "raise")
STEP_SOURCES = ("qp", "shifted_plan", "hold")
_BUDGET_STATUSES = (SolverStatus.MAX_ITER, SolverStatus.TIME_LIMIT)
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
DEFAULT_LOG_SIZE = 100_000
"""Records kept by ``record=True`` (about 2.8 hours at 10 Hz)."""


@dataclass(frozen=True)
class FallbackSettings:
    """When a QP answer is used, and what happens otherwise.

    A solution is accepted when its status is in ``accept`` and the toolkit's own primal residual
    is at most ``max_primal_residual·(1 + ‖h‖∞)``. Otherwise the controller applies the previous
    plan shifted by one move, and when there is none left it holds the last input. Whatever the
    source, the applied input is finally clamped to the hard amplitude and rate limits.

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
    ±:data:`DEFAULT_PLAUSIBLE_MAGNITUDE` (1e6 output units) only exclude values no physical
    output reaches while keeping every QP vector below about 1e12·‖Φ‖ — far from the magnitudes
    (1e300) that stall or break the QP backends; a vehicle preset narrows them to its real
    ranges (e.g. :data:`mpc_casadi.models.delphin2_mpc.ONBOARD_FALLBACK`).

    ``cold_retry``: when the QP answer is not accepted and is not a verified property of the
    problem (a certified infeasibility, non-convexity, invalid input) nor a time-out, the
    backend is reset —
    :meth:`QPBackend.reset_warm_start`, a fresh workspace where the library needs it — and the
    same QP is solved once more before falling back (counted in :attr:`StepCounters.cold_retries`
    and the step record's ``cold_retry``).

    ``solve_time_periods``: every backend with a native time limit
    (:func:`mpc_casadi.solvers.backend_info`, ``bound == "time"``) gets a per-solve limit of
    this many control periods ``plant.dt``; ``0`` disables it. The default, 30 periods (3 s at
    10 Hz), ends the measured stalls (26–163 s on absurd data) without cutting a normal solve
    short on a loaded machine (OSQP at its 20 000-iteration cap on the soft-ceiling loop took up
    to 1.1 s per solve at a load of 10 on 2 cores). A real-time deployment sets 1.0 or less. A
    time-out is not retried. Backends bounded only by iterations keep their iteration caps;
    ``bound == "none"`` backends (quadprog) are unbounded.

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
    max_innovation: Any = 1e3
    reacquire_after: int = 10
    init_samples: int = 1
    setpoint_min: Any = -np.inf
    setpoint_max: Any = np.inf
    partial_measurements: bool = False
    output_min: Any = -DEFAULT_PLAUSIBLE_MAGNITUDE
    output_max: Any = DEFAULT_PLAUSIBLE_MAGNITUDE
    setpoint_valid_min: Any = -DEFAULT_PLAUSIBLE_MAGNITUDE
    setpoint_valid_max: Any = DEFAULT_PLAUSIBLE_MAGNITUDE
    cold_retry: bool = True
    solve_time_periods: float = 30.0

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
            _check_range(getattr(self, lo_name), getattr(self, hi_name), lo_name, hi_name)
        if not isinstance(self.cold_retry, (bool, np.bool_)):
            raise ValidationError(
                f"cold_retry must be one of [True, False], got {self.cold_retry!r}"
            )
        positive_float(self.solve_time_periods, "solve_time_periods", allow_zero=True)
        try:
            gate = np.atleast_1d(np.asarray(self.max_innovation, dtype=float))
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
        if sol.status.value not in self.accept or not np.isfinite(sol.x).all():
            return False
        primal = sol.residuals.primal
        if primal != primal or primal == np.inf:
            return False
        return primal <= self.max_primal_residual * sol.info.get("h_scale", 1.0)


def _split_output_constraints(
    value: Any,
) -> tuple[SoftOutputConstraints | None, OutputConstraints | None]:
    """Sort ``output_constraints`` into its soft and hard parts."""
    items = value if isinstance(value, (tuple, list)) else (value,)
    soft = hard = None
    for item in items:
        if item is None:
            continue
        if isinstance(item, SoftOutputConstraints) and soft is None:
            soft = item
        elif isinstance(item, OutputConstraints) and hard is None:
            hard = item
        else:
            raise ValidationError(
                "output_constraints must be a SoftOutputConstraints, an OutputConstraints or a "
                f"tuple of one of each, got {value!r}"
            )
    return soft, hard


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
    statuses: dict[str, int] = field(default_factory=dict)


class MPCController:
    """Offset-free linear MPC on Wang's augmented model, for any discrete (A, B, C).

    Parameters
    ----------
    plant
        Discrete linear model of the plant (use :meth:`LinearModel.discretize` or
        :meth:`from_casadi`), or a discrete :class:`control.StateSpace` with ``D = 0``.
    settings
        Horizons, weights and formulation.
    constraints
        Hard input limits (default: none).
    backend
        Name of a QP backend from :mod:`mpc_casadi.solvers` (default ``"hildreth"``).
    backend_settings
        The backend's settings dataclass (default: its defaults).
    observer
        An :class:`AugmentedObserver` on the augmented model (default: the onboard dual-LQR
        design with Q = I, R = 50·I).
    u0
        Initial input, inside the amplitude bounds (default: the point of [u_min, u_max] nearest 0).
    fallback
        Acceptance rule and fallback ladder.
    output_constraints
        Output limits: a :class:`SoftOutputConstraints` (exact L1 penalty, always feasible), an
        :class:`OutputConstraints` (hard rows; infeasible QPs go down the fallback ladder), or
        a tuple of one of each.
    record
        Keep a :class:`StepRecord` per step in :attr:`log`: ``True`` keeps the last
        :data:`DEFAULT_LOG_SIZE` records (so a long deployment does not grow without bound), an
        integer keeps that many, ``False`` none. :attr:`counters` always count every step.
    measured_disturbance
        The plant's measured-disturbance input matrix ``B_d`` (nx × nd, discrete, e.g. from
        :func:`mpc_casadi.disturbance.split_inputs`): the plant is
        ``x(k+1) = A x + B u + B_d d``. The measured ``d(k)`` given to :meth:`make_step` is fed
        forward over the horizon (held constant) and into the observer's time update.
        None (default): no measured disturbance.

    """

    def __init__(
        self,
        plant: LinearModel | Any,
        settings: MPCSettings,
        constraints: InputConstraints | None = None,
        *,
        backend: str = "hildreth",
        backend_settings: Any = None,
        observer: AugmentedObserver | None = None,
        u0: Any = None,
        fallback: FallbackSettings | None = None,
        record: bool | int = True,
        output_constraints: Any = None,
        measured_disturbance: Any = None,
    ) -> None:
        from .solvers import make_backend

        plant = as_linear_model(plant, "plant")
        if not plant.is_discrete:
            raise ValidationError("plant must be discrete: call plant.discretize(dt) first")
        if not isinstance(settings, MPCSettings):
            raise ValidationError(f"settings must be MPCSettings, got {type(settings).__name__}")
        self.plant = plant
        self.settings = settings
        self.constraints = (constraints or InputConstraints.unconstrained(plant.nu)).broadcast(
            plant.nu
        )
        self.fallback = fallback or FallbackSettings()
        soft, hard = _split_output_constraints(output_constraints)
        Bd = None
        if measured_disturbance is not None:
            Bd = disturbance_matrix(measured_disturbance, plant)
        self.measured_disturbance = Bd
        self.formulation: Formulation = build_formulation(
            plant, settings, self.constraints, soft, hard, Bd
        )
        self._Bda = None if Bd is None else augment_disturbance(plant, Bd)
        aug = self.formulation.augmented
        if observer is None:
            observer = AugmentedObserver.dual_lqr(aug)
        elif observer.model.nx != aug.nx or observer.model.ny != aug.ny:
            raise DimensionError(
                f"observer is for {observer.model.nx} states / {observer.model.ny} outputs, "
                f"the augmented model has {aug.nx} / {aug.ny}"
            )
        self.observer = observer
        fb = self.fallback
        gate = _per_output(fb.max_innovation, "max_innovation", plant.ny)
        self._gate = None if np.all(np.isinf(gate)) else gate
        self._r_min = _per_output(fb.setpoint_min, "setpoint_min", plant.ny)
        self._r_max = _per_output(fb.setpoint_max, "setpoint_max", plant.ny)
        self._clip_setpoint = bool(np.any(np.isfinite(self._r_min) | np.isfinite(self._r_max)))
        self._y_range = (
            _per_output(fb.output_min, "output_min", plant.ny),
            _per_output(fb.output_max, "output_max", plant.ny),
        )
        self._r_range = (
            _per_output(fb.setpoint_valid_min, "setpoint_valid_min", plant.ny),
            _per_output(fb.setpoint_valid_max, "setpoint_valid_max", plant.ny),
        )
        self.backend_name = backend
        self.backend = make_backend(backend, self.formulation.template(), backend_settings)
        if fb.solve_time_periods > 0:
            self.backend.set_time_limit(fb.solve_time_periods * float(plant.dt))
        self._u0 = self._initial_input(u0)
        if isinstance(record, bool):
            self._log_size = DEFAULT_LOG_SIZE if record else 0
        else:
            self._log_size = positive_int(record, "record")
        self.record = self._log_size > 0
        self.reset()

    # -- construction helpers -------------------------------------------------------------------
    @classmethod
    def from_casadi(
        cls,
        model: Model,
        x_op: Any,
        u_op: Any,
        dt: float,
        settings: MPCSettings,
        constraints: InputConstraints | None = None,
        **kwargs: Any,
    ) -> MPCController:
        """Linearise a CasADi model at ``(x_op, u_op)``, discretise (ZOH), build the controller.

        Without ``u0`` the controller starts from the trim input ``u_op`` (clipped into the
        amplitude bounds), so a plant held at its operating point stays there.
        """
        plant = model.linearize(x_op, u_op).discretize(dt)
        if kwargs.get("u0") is None:
            kwargs["u0"] = cls._initial_input_near(u_op, constraints, plant.nu)
        return cls(plant, settings, constraints, **kwargs)

    @staticmethod
    def _initial_input_near(
        target: Any, constraints: InputConstraints | None, nu: int
    ) -> np.ndarray:
        """The point of [u_min, u_max] nearest ``target`` (a scalar or one value per input)."""
        c = (constraints or InputConstraints.unconstrained(nu)).broadcast(nu)
        return np.clip(as_vector(target, "u_op", nu), c.u_min, c.u_max)

    def _initial_input(self, u0: Any) -> np.ndarray:
        c = self.constraints
        if u0 is None:
            return self._initial_input_near(0.0, c, c.nu)
        return c.check_input(u0, "u0").copy()

    # -- loop -----------------------------------------------------------------------------------
    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.plant.nu

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.plant.ny

    @property
    def initial_input(self) -> np.ndarray:
        """The input the controller starts from (and returns to on :meth:`reset`)."""
        return self._u0.copy()

    @property
    def u(self) -> np.ndarray:
        """The input applied at the last step (the controller's internal input; no windup)."""
        return self._u.copy()

    def reset(self, u0: Any = None, x_hat: Any = None) -> None:
        """Restart: input back to ``u0``; observer, plan, log and counters cleared."""
        self._u = self._u0.copy() if u0 is None else self.constraints.check_input(u0, "u0").copy()
        self.observer.reset(x_hat)
        self.backend.reset_warm_start()
        self._plan: np.ndarray | None = None
        self._plan_moves = 0
        self._gated: list[np.ndarray] = []
        self._init_candidates: list[np.ndarray] = []
        self.last_error = ""
        self._r_last: np.ndarray | None = None
        self._d_last: np.ndarray | None = None
        self.log: list[StepRecord] = []
        self.counters = StepCounters()

    def _check_signal(
        self, value: Any, name: str, size: int, valid: tuple[np.ndarray, np.ndarray]
    ) -> tuple[np.ndarray | None, bool]:
        """Shape check (raises), then NaN/inf or outside the plausibility range → (None, False)."""
        lo, hi = valid
        if isinstance(value, np.ndarray) and value.dtype == np.float64 and value.shape == (size,):
            if np.all((value >= lo) & (value <= hi)):  # the per-step fast path (False for NaN)
                return value, True
        arr = None if value is None else to_float_array(value, name).reshape(-1)
        if arr is None or arr.shape[0] != size:
            got = None if arr is None else arr.shape
            raise DimensionError(f"{name} must be a vector of length {size}, got {got}")
        if np.all((arr >= lo) & (arr <= hi)):
            return arr, True
        if self.fallback.on_invalid_input == "raise":
            if not np.all(np.isfinite(arr)):
                raise ValidationError(f"{name} contains NaN or infinite entries: {arr.tolist()}")
            raise ValidationError(
                f"{name} has implausible entries (outside {lo.tolist()} … {hi.tolist()}): "
                f"{arr.tolist()}"
            )
        return None, False

    def _check_setpoint(self, r: Any) -> tuple[np.ndarray | None, bool]:
        """A constant set-point (ny,) or a preview (Np, ny); see :meth:`make_step`."""
        if isinstance(r, np.ndarray) and r.ndim == 1:
            return self._check_signal(r, "r", self.ny, self._r_range)
        arr = None if r is None else to_float_array(r, "r")
        if arr is None or arr.ndim != 2 or 1 in arr.shape:  # a row or column vector is a vector
            return self._check_signal(
                r if arr is None else arr.reshape(-1), "r", self.ny, self._r_range
            )
        shape = (self.settings.Np, self.ny)
        if arr.shape != shape:
            raise DimensionError(
                f"r must be a vector of length {self.ny} or a reference preview of shape "
                f"(Np, ny) = {shape}, got {arr.shape}"
            )
        lo, hi = self._r_range
        if np.all((arr >= lo) & (arr <= hi)):  # per output, on every preview row (False for NaN)
            return arr, True
        if self.fallback.on_invalid_input == "raise":
            raise ValidationError("r contains NaN, infinite or implausible entries")
        return None, False

    def _disturbance_move(self, d: Any) -> np.ndarray | None:
        """Δd(k) of the measured disturbance (None: no move, or no disturbance configured)."""
        if self._Bda is None:
            if d is not None:
                raise ValidationError(
                    "d was given but the controller has no measured disturbance; build it "
                    "with MPCController(..., measured_disturbance=Bd)"
                )
            return None
        if d is None:
            return None
        nd = self._Bda.shape[1]
        big = np.full(nd, DEFAULT_PLAUSIBLE_MAGNITUDE)
        d_arr, ok = self._check_signal(d, "d", nd, (-big, big))
        if not ok:  # "hold": keep the last valid value (no move)
            self.counters.invalid_disturbance += 1
            return None
        last, self._d_last = self._d_last, d_arr.copy()
        return None if last is None else d_arr - last

    def _check_partial(self, y: Any) -> tuple[np.ndarray | None, bool, np.ndarray | None]:
        """A measurement in which NaN marks outputs without a sample (``partial_measurements``)."""
        arr = None if y is None else to_float_array(y, "y").reshape(-1)
        if arr is None or arr.shape[0] != self.ny:
            got = None if arr is None else arr.shape
            raise DimensionError(f"y must be a vector of length {self.ny}, got {got}")
        missing = np.isnan(arr)
        if not missing.any() or missing.all() or np.any(np.isinf(arr)):
            return (*self._check_signal(arr, "y", self.ny, self._y_range), None)
        mask = ~missing
        gate = self._gate
        if self.observer.initialized and gate is not None:
            innov = arr[mask] - self.observer.predicted_output()[mask]
            if not np.all(np.abs(innov) <= gate[mask]):
                return None, False, None
        self.counters.partial_measurement += 1
        return arr, True, mask

    def make_step(self, y: Any, r: Any, d: Any = None) -> np.ndarray:
        """One control step: measured outputs ``y`` and set-point ``r`` in, applied input out.

        ``r`` is a constant set-point (length ny) or a preview of the reference over the
        prediction horizon, shape (Np, ny): row i is the set-point for y(k+i+1).
        ``d`` is the measured disturbance d(k) (length nd; only with ``measured_disturbance``):
        its move since the last step is fed forward; None, or a NaN with the ``"hold"`` policy,
        means no move. With ``FallbackSettings(partial_measurements=True)`` a NaN in some
        outputs of ``y`` means that those outputs have no sample this period.

        Returns
        -------
        ndarray
            The input to apply now, inside the amplitude and rate limits.

        """
        t0 = time.perf_counter()
        mask = None
        if self.fallback.partial_measurements:
            y_arr, y_ok, mask = self._check_partial(y)
        else:
            y_arr, y_ok = self._check_signal(y, "y", self.ny, self._y_range)
        r_arr, r_ok = self._check_setpoint(r)
        dd = self._disturbance_move(d)
        if y_ok and mask is None and not self._plausible(y_arr):
            y_arr, y_ok = None, False
        if not y_ok:
            self.counters.invalid_measurement += 1
        if not r_ok:
            self.counters.invalid_setpoint += 1
            r_arr = self._r_last
        elif self._clip_setpoint:
            r_arr = np.minimum(np.maximum(r_arr, self._r_min), self._r_max)
        x_hat = self.observer.make_step(y_arr) if mask is None else (
            self.observer.make_step(y_arr, mask)
        )
        u_prev = self._u
        nu = self.nu
        sol: QPSolution | None = None
        status = SolverStatus.INVALID_INPUT
        retried = False
        accepted = False
        if r_arr is not None and self.observer.initialized:
            # never solve on an estimate that no valid measurement has ever informed
            self._r_last = r_arr.copy()
            try:
                self.backend.update(**self.formulation.vectors(x_hat, r_arr, u_prev, dd))
                sol = self.backend.solve()
                accepted = self._accepted(sol)
                if (
                    not accepted
                    and self.fallback.cold_retry
                    and sol.status not in NO_RETRY_STATUSES
                ):
                    retried = True
                    self.counters.cold_retries += 1
                    self.backend.reset_warm_start()
                    sol = self.backend.solve()
                    accepted = self._accepted(sol)
                status = sol.status
            except Exception as exc:  # a failing backend must not stop the loop: fall back
                status = SolverStatus.NUMERICAL_ERROR
                self.last_error = f"{type(exc).__name__}: {exc}"
        du_plan, source = self._choose(sol, accepted)
        u = self.constraints.clamp(u_prev, du_plan[:nu])
        du_applied = u - u_prev
        if dd is None:
            self.observer.predict(du_applied)
        else:
            self.observer.predict(du_applied, self._Bda @ dd)
        self._u = u
        c = self.counters
        setattr(c, source, getattr(c, source) + 1)
        c.statuses[status.value] = c.statuses.get(status.value, 0) + 1
        if self.record:
            self.log.append(
                StepRecord(
                    u=u.copy(),
                    du_applied=du_applied,
                    du_solver=du_plan[:nu].copy(),
                    x_hat=x_hat.copy(),
                    status=status,
                    iterations=sol.iterations if sol is not None else 0,
                    source=source,
                    solve_time=sol.solve_time if sol is not None else 0.0,
                    step_time=time.perf_counter() - t0,
                    primal_residual=sol.residuals.primal if sol is not None else float("nan"),
                    measurement_ok=y_ok,
                    setpoint_ok=r_ok,
                    budget_overrun=sol is not None and sol.status in _BUDGET_STATUSES,
                    cold_retry=retried,
                )
            )
            if len(self.log) > 2 * self._log_size:  # amortised trim: keep the newest records
                del self.log[: -self._log_size]
        return u.copy()

    def _plausible(self, y: np.ndarray) -> bool:
        """Innovation gate with re-acquisition (see :class:`FallbackSettings`)."""
        gate = self._gate
        if gate is None:
            return True
        if not self.observer.initialized:
            cands = self._init_candidates
            if cands and not np.all(np.abs(y - cands[-1]) <= gate):
                cands.clear()
            cands.append(y)
            if len(cands) >= self.fallback.init_samples:
                cands.clear()
                return True
            return False
        if np.all(np.abs(y - self.observer.predicted_output()) <= gate):
            self._gated = []
            return True
        if self._gated and not np.all(np.abs(y - self._gated[-1]) <= gate):
            self._gated = []
        self._gated.append(y)
        if len(self._gated) >= self.fallback.reacquire_after:
            self._gated = []
            self.observer.reinitialize(y)
            self._plan, self._plan_moves = None, 0
            self.backend.reset_warm_start()
            self.counters.reacquired += 1
            return True
        return False

    def _accepted(self, sol: QPSolution) -> bool:
        return self.fallback.accepts(sol)

    def _choose(self, sol: QPSolution | None, accepted: bool) -> tuple[np.ndarray, str]:
        """Accepted QP plan, else the previous plan shifted by one move, else hold (Δu = 0)."""
        nu = self.nu
        if sol is not None and accepted:
            self._plan = self.formulation.delta_u(sol.x).copy()
            self._plan_moves = self.formulation.settings.Nc
            return self._plan, "qp"
        self.backend.reset_warm_start()
        if self._plan is not None and self._plan_moves > 1:
            self._plan = np.concatenate([self._plan[nu:], np.zeros(nu)])
            self._plan_moves -= 1
            return self._plan, "shifted_plan"
        self._plan, self._plan_moves = None, 0
        return np.zeros(self.formulation.settings.Nc * nu), "hold"

    # -- interoperability (thin wrappers) ------------------------------------------------------
    def unconstrained_loop(self, plant: Any = None) -> Any:
        """The unconstrained closed loop as a linear system, with poles, stability and margins.

        See :func:`mpc_casadi.loop_analysis.unconstrained_loop` (``plant`` default: the
        controller's own model).
        """
        from .loop_analysis import unconstrained_loop

        return unconstrained_loop(self, plant)

    def casadi_step(self, **kwargs: Any) -> Any:
        """The step law as a ``casadi.Function`` ``(x_hat, r, u_prev) -> (u, du)``.

        See :func:`mpc_casadi.casadi_export.casadi_step` for the keyword arguments.
        """
        from .casadi_export import casadi_step

        return casadi_step(self, **kwargs)

    # -- compiled run time ----------------------------------------------------------------------
    def compile(self, **kwargs: Any) -> Any:
        """Return this controller as generated C code behind the same ``make_step``, log, counters.

        A thin entry point to :class:`mpc_casadi.codegen.runtime.CompiledRuntime` (keyword
        arguments are passed on: ``record``, ``work_dir``, ``cc``); needs a C compiler, the
        condensed formulation and the Hildreth backend (any settings but a ``time_limit``).

        Raises
        ------
        CodegenError
            When the controller uses a feature the generated step lacks, or the build fails.

        """
        from .codegen.runtime import CompiledRuntime

        return CompiledRuntime(self, **kwargs)
