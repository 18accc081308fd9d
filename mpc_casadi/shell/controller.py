"""The controller shell: one ``make_step`` around each controller's estimate / solve part."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.errors import ConcurrentUseError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import positive_int, to_float_array
from mpc_casadi.shell.defaults import ScreeningLimits, derived_gate_and_range
from mpc_casadi.shell.fallback import FallbackSettings, _per_output
from mpc_casadi.shell.gate import GATE_REACQUIRE, GATE_REJECT, InnovationGate
from mpc_casadi.shell.ladder import FallbackLadder
from mpc_casadi.shell.records import DEFAULT_LOG_SIZE, StepCounters, StepRecord
from mpc_casadi.shell.screening import SignalScreen
from mpc_casadi.shell.stuck import StuckSensorDetector

_NO_INFO: dict[str, Any] = {}


def resolve_screening(
    fallback: FallbackSettings,
    n_meas: int,
    n_ref: int,
    meas_scale: tuple[np.ndarray, np.ndarray],
    ref_scale: tuple[np.ndarray, np.ndarray],
    meas_op: np.ndarray,
    ref_op: np.ndarray,
) -> ScreeningLimits:
    """The per-output gate and ranges of ``fallback``, derived (:mod:`.defaults`) where None.

    ``meas_scale``/``ref_scale`` are the reaches (:func:`.defaults.output_reach`) of the
    measured outputs and of the set-point's outputs, ``meas_op``/``ref_op`` their operating
    points.
    """
    fb = fallback
    gate_d, y_lo_d, y_hi_d = derived_gate_and_range(meas_scale, meas_op)
    _, r_lo_d, r_hi_d = derived_gate_and_range(ref_scale, ref_op)
    gate = gate_d if fb.max_innovation is None else _per_output(
        fb.max_innovation, "max_innovation", n_meas
    )
    if fb.output_min is None:
        y_lo, y_hi = y_lo_d, y_hi_d
    else:
        y_lo = _per_output(fb.output_min, "output_min", n_meas)
        y_hi = _per_output(fb.output_max, "output_max", n_meas)
    if fb.setpoint_valid_min is None:
        r_lo, r_hi = r_lo_d, r_hi_d
    else:
        r_lo = _per_output(fb.setpoint_valid_min, "setpoint_valid_min", n_ref)
        r_hi = _per_output(fb.setpoint_valid_max, "setpoint_valid_max", n_ref)
    return ScreeningLimits(
        gate=None if np.all(np.isinf(gate)) else gate,
        output_min=y_lo,
        output_max=y_hi,
        setpoint_valid_min=r_lo,
        setpoint_valid_max=r_hi,
        setpoint_min=_per_output(fb.setpoint_min, "setpoint_min", n_ref),
        setpoint_max=_per_output(fb.setpoint_max, "setpoint_max", n_ref),
    )


class ControllerShell:
    """What every controller shares: ``make_step(y, r, d=None)`` as a template method.

    Per step: screen the measurement and the set-point (shape, NaN/inf, plausibility ranges:
    :class:`~mpc_casadi.shell.screening.SignalScreen`), detect a stuck sensor
    (:class:`~mpc_casadi.shell.stuck.StuckSensorDetector`), apply the innovation gate with
    initialisation and re-acquisition (:class:`~mpc_casadi.shell.gate.InnovationGate`), clip
    the set-point into its safety range, let the controller estimate and solve, choose the move
    from the fallback ladder (:class:`~mpc_casadi.shell.ladder.FallbackLadder`), clamp it to the
    hard input limits, count it and record it. The settings are
    :class:`~mpc_casadi.FallbackSettings`.

    A controller object serves one thread at a time: a call from a second thread while a step
    runs raises :class:`~mpc_casadi.ConcurrentUseError` (nothing changes); separate
    controllers in separate threads are independent.

    A subclass implements ``_estimator_initialized``, ``_predicted_output``, ``_reacquire``,
    ``_estimate``, ``_solve`` and ``_advance`` (and may override ``_screen_setpoint``,
    ``_disturbance_move``, ``_on_fallback``, ``_before_step``, ``_make_record``).
    """

    _absolute_plan = False
    constraints: InputConstraints

    # -- set-up ---------------------------------------------------------------------------------
    def _init_shell(
        self,
        fallback: FallbackSettings,
        limits: ScreeningLimits,
        n_meas: int,
        n_ref: int,
        record: bool | int,
    ) -> None:
        fb = fallback
        self.screening = limits
        raise_invalid = fb.on_invalid_input == "raise"
        self._y_screen = SignalScreen(
            "y", n_meas, limits.output_min, limits.output_max, raise_invalid
        )
        self._r_screen = SignalScreen(
            "r", n_ref, limits.setpoint_valid_min, limits.setpoint_valid_max, raise_invalid
        )
        self._gate = InnovationGate(limits.gate, fb.reacquire_after, fb.init_samples)
        self._r_min, self._r_max = limits.setpoint_min, limits.setpoint_max
        self._clip_setpoint = bool(np.any(np.isfinite(self._r_min) | np.isfinite(self._r_max)))
        self._stuck = StuckSensorDetector(n_meas, fb.stuck_after, self.constraints.u_max)
        self._skip_stuck = fb.on_stuck_sensor == "skip"
        self._ladder = FallbackLadder(self.constraints.nu, self._absolute_plan)
        if isinstance(record, bool):
            self._log_size = DEFAULT_LOG_SIZE if record else 0
        else:
            self._log_size = positive_int(record, "record")
        self.record = self._log_size > 0
        self._lock = threading.RLock()

    def _reset_shell(self) -> None:
        self._ladder.clear()
        self._gate.reset()
        self._stuck.reset()
        self._r_last: np.ndarray | None = None
        self.last_error = ""
        self.log: list[StepRecord] = []
        self.counters = StepCounters()

    # -- thread guard ---------------------------------------------------------------------------
    def _enter(self) -> None:
        if not self._lock.acquire(blocking=False):
            raise ConcurrentUseError(
                f"this {type(self).__name__} is stepping in another thread; a controller serves "
                "one thread at a time (build one controller per thread)"
            )

    def _exit(self) -> None:
        self._lock.release()

    # -- the step -------------------------------------------------------------------------------
    def make_step(self, y: Any, r: Any, d: Any = None) -> np.ndarray:
        """One control step: measured outputs ``y`` and set-point ``r`` in, applied input out.

        Returns
        -------
        ndarray
            The input to apply now, inside the amplitude and rate limits.

        Raises
        ------
        DimensionError
            When ``y`` or ``r`` has the wrong shape.
        ValidationError
            For NaN/inf or implausible input with ``on_invalid_input="raise"``.
        ConcurrentUseError
            When another thread is stepping this controller.

        """
        self._enter()
        try:
            t0 = time.perf_counter()
            self._before_step()
            return self._run_step(y, r, d, t0)
        finally:
            self._lock.release()

    def _run_step(self, y: Any, r: Any, d: Any, t0: float) -> np.ndarray:
        fb = self.fallback
        c = self.counters
        mask = None
        if fb.partial_measurements:
            y_arr, y_ok, mask = self._check_partial(y)
        else:
            y_arr, y_ok = self._y_screen.check(y)
        r_arr, r_ok = self._screen_setpoint(r)
        dd = self._disturbance_move(d)
        stuck = False
        if self._stuck.after:
            stuck = self._stuck.update(y_arr if y_ok and mask is None else None)
            if stuck:
                c.stuck_sensor += 1
                if self._skip_stuck:
                    y_arr, y_ok = None, False
        reacquired = False
        gate = self._gate
        if y_ok and mask is None and gate.limit is not None:
            if not self._estimator_initialized():
                if not gate.initial(y_arr):
                    y_arr, y_ok = None, False
            else:
                verdict = gate.check(y_arr, self._predicted_output)
                if verdict == GATE_REJECT:
                    y_arr, y_ok = None, False
                elif verdict == GATE_REACQUIRE:
                    reacquired = True
                    self._ladder.clear()
                    self._reacquire(y_arr)
                    c.reacquired += 1
        if not y_ok:
            c.invalid_measurement += 1
        if not r_ok:
            c.invalid_setpoint += 1
            r_arr = self._r_last
        elif self._clip_setpoint:
            r_arr = np.minimum(np.maximum(r_arr, self._r_min), self._r_max)
        x_hat = self._estimate(y_arr, mask, reacquired)
        u_prev = self._u
        moves = None
        status = SolverStatus.INVALID_INPUT
        info = _NO_INFO
        if r_arr is not None and self._estimator_initialized():
            # never solve on an estimate that no valid measurement has ever informed
            self._r_last = r_arr.copy()
            try:
                moves, status, info = self._solve(x_hat, r_arr, u_prev, dd)
            except Exception as exc:  # a failing solver must not stop the loop: fall back
                moves, status = None, SolverStatus.NUMERICAL_ERROR
                self.last_error = f"{type(exc).__name__}: {exc}"
        if moves is None:
            self._on_fallback()
        du_plan, source = self._ladder.step(moves, u_prev)
        u = self.constraints.clamp(u_prev, du_plan)
        du_applied = u - u_prev
        self._advance(u, du_applied, dd)
        self._u = u
        if self._stuck.after:
            self._stuck.input_moved(du_applied, u)
        setattr(c, source, getattr(c, source) + 1)
        c.statuses[status.value] = c.statuses.get(status.value, 0) + 1
        if self.record:
            self.log.append(
                self._make_record(
                    u, du_applied, du_plan, x_hat, status, source, info, y_ok, r_ok, stuck, t0
                )
            )
            if len(self.log) > 2 * self._log_size:  # amortised trim: keep the newest records
                del self.log[: -self._log_size]
        return u.copy()

    def _make_record(
        self, u: np.ndarray, du_applied: np.ndarray, du_plan: np.ndarray, x_hat: np.ndarray,
        status: SolverStatus, source: str, info: dict[str, Any], y_ok: bool, r_ok: bool,
        stuck: bool, t0: float,
    ) -> StepRecord:
        return StepRecord(
            u=u.copy(),
            du_applied=du_applied,
            du_solver=du_plan,
            x_hat=x_hat.copy(),
            status=status,
            iterations=info.get("iterations", 0),
            source=source,
            solve_time=info.get("solve_time", 0.0),
            step_time=time.perf_counter() - t0,
            primal_residual=info.get("primal_residual", float("nan")),
            measurement_ok=y_ok,
            setpoint_ok=r_ok,
            budget_overrun=info.get("budget_overrun", False),
            cold_retry=info.get("cold_retry", False),
            stuck_sensor=stuck,
        )

    def _check_partial(self, y: Any) -> tuple[np.ndarray | None, bool, np.ndarray | None]:
        """A measurement in which NaN marks outputs without a sample (``partial_measurements``)."""
        screen = self._y_screen
        arr = screen.as_vector(y)
        missing = np.isnan(arr)
        if not missing.any() or missing.all() or np.any(np.isinf(arr)):
            return (*screen.check(arr), None)
        mask = ~missing
        if not np.all((arr[mask] >= screen.lo[mask]) & (arr[mask] <= screen.hi[mask])):
            return (*screen.reject(arr), None)
        if self._estimator_initialized() and self._gate.limit is not None:
            if not self._gate.within(arr, self._predicted_output(), mask):
                return None, False, None
        self.counters.partial_measurement += 1
        return arr, True, mask

    # -- hooks with a default -------------------------------------------------------------------
    def _before_step(self) -> None:
        """Called first in :meth:`make_step` (the NMPC prepares here)."""

    def _screen_setpoint(self, r: Any) -> tuple[np.ndarray | None, bool]:
        return self._r_screen.check(r)

    def _disturbance_move(self, d: Any) -> Any:
        if d is not None:
            raise ValidationError(
                f"d was given but this {type(self).__name__} has no measured disturbance"
            )
        return None

    def _on_fallback(self) -> None:
        """Called when a step has no accepted answer."""

    # -- hooks every controller implements ------------------------------------------------------
    def _estimator_initialized(self) -> bool:
        raise NotImplementedError

    def _predicted_output(self) -> np.ndarray:
        raise NotImplementedError

    def _reacquire(self, y: np.ndarray) -> None:
        raise NotImplementedError

    def _estimate(self, y: np.ndarray | None, mask: np.ndarray | None, reacquired: bool) -> Any:
        raise NotImplementedError

    def _solve(
        self, x_hat: Any, r: np.ndarray, u_prev: np.ndarray, dd: Any
    ) -> tuple[np.ndarray | None, SolverStatus, dict[str, Any]]:
        raise NotImplementedError

    def _advance(self, u: np.ndarray, du_applied: np.ndarray, dd: Any) -> None:
        raise NotImplementedError


def preview_or_vector(
    screen: SignalScreen, r: Any, Np: int
) -> tuple[np.ndarray | None, bool]:
    """Screen a set-point that is a vector or a preview of shape ``(Np, n)``."""
    if isinstance(r, np.ndarray) and r.ndim == 1:
        return screen.check(r)
    arr = None if r is None else to_float_array(r, "r")
    if arr is None or arr.ndim != 2 or 1 in arr.shape:  # a row or column vector is a vector
        return screen.check(r if arr is None else arr.reshape(-1))
    from mpc_casadi.core.errors import DimensionError

    shape = (Np, screen.size)
    if arr.shape != shape:
        raise DimensionError(
            f"r must be a vector of length {screen.size} or a reference preview of shape "
            f"(Np, ny) = {shape}, got {arr.shape}"
        )
    if screen.inside(arr):  # per output, on every preview row (False for NaN)
        return arr, True
    if screen.raise_invalid:
        raise ValidationError("r contains NaN, infinite or implausible entries")
    return None, False


__all__ = ["ControllerShell", "preview_or_vector", "resolve_screening"]
