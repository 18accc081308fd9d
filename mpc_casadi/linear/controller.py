"""The MPC controller: measurement and set-point in, applied input out, with a fallback ladder."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from mpc_casadi.core.constraints import InputConstraints, OutputConstraints, SoftOutputConstraints
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel, as_linear_model
from mpc_casadi.core.model import Model
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import (
    as_vector,
    positive_int,
    to_float_array,
)
from mpc_casadi.estimation.observer import AugmentedObserver
from mpc_casadi.linear.disturbance import augment_disturbance, disturbance_matrix
from mpc_casadi.linear.formulation import Formulation, build_formulation
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.shell.fallback import (
    _BUDGET_STATUSES,
    DEFAULT_PLAUSIBLE_MAGNITUDE,
    NO_RETRY_STATUSES,
    FallbackSettings,
    _per_output,
)
from mpc_casadi.shell.records import DEFAULT_LOG_SIZE, StepCounters, StepRecord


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
        Name of a QP backend from :mod:`mpc_casadi.qp.solvers` (default ``"hildreth"``).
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
        :func:`mpc_casadi.linear.disturbance.split_inputs`): the plant is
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
        from mpc_casadi.qp.solvers import make_backend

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
        *,
        p: Any = None,
        **kwargs: Any,
    ) -> MPCController:
        """Linearise a CasADi model at ``(x_op, u_op)``, discretise (ZOH), build the controller.

        Without ``u0`` the controller starts from the trim input ``u_op`` (clipped into the
        amplitude bounds), so a plant held at its operating point stays there. ``p``: the
        model parameters to linearise at (None: the nominal values).
        """
        plant = model.linearize(x_op, u_op, p).discretize(dt)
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
