"""Step-response metrics exactly as the seed paper defines them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import positive_float, to_float_array

DEFAULT_STABLE_WINDOW = 10.0
"""Seconds a long run must stay in the band after settling (the paper's runs last ≥ 40 s)."""


@dataclass(frozen=True)
class StepMetrics:
    """Overshoot (% of step), settling time (s, NaN if never settled), final value, stability."""

    overshoot_pct: float
    settling_time: float
    final_value: float
    stable: bool


def step_metrics(
    t: np.ndarray,
    y: np.ndarray,
    y_start: float,
    y_target: float,
    *,
    band: float = 0.10,
    stable_window: float | None = None,
) -> StepMetrics:
    """Metrics of a step response from ``y_start`` to ``y_target``.

    - overshoot: ``max(0, max over the run of (y − target)·sign(step)) / |step| · 100``;
    - settling time: the time, counted from the start, at which ``y`` enters and then stays within
      ``±band·|step|`` of the target until the end of the run. A run that only enters the band in
      its last ``stable_window`` seconds has not shown that it stays: NaN (never settled);
    - stable: the response settled in that sense (the paper's unstable runs oscillate about the
      set-point with a large amplitude and never settle).

    ``stable_window`` (seconds): ``None`` (default) scales it with the run,
    ``min(DEFAULT_STABLE_WINDOW, duration / 4)`` — 10 s for runs of 40 s or longer (the paper's
    study), 2.5 s for a 10 s run; a number is used as given (0: entering the band for good is
    enough).
    """
    t = to_float_array(t, "t")
    y = to_float_array(y, "y")
    if t.shape != y.shape or t.ndim != 1 or t.size < 2:
        raise ValidationError(
            f"t and y must be 1-D of equal length ≥ 2, got {t.shape} and {y.shape}"
        )
    duration = float(t[-1] - t[0])
    if stable_window is None:
        stable_window = min(DEFAULT_STABLE_WINDOW, 0.25 * duration)
    stable_window = positive_float(stable_window, "stable_window", allow_zero=True)
    step = y_target - y_start
    if step == 0:
        raise ValidationError("the step size y_target − y_start must be non-zero")
    s = np.sign(step)
    err = (y - y_target) * s
    overshoot = max(0.0, float(np.max(err))) / abs(step) * 100.0
    outside = np.abs(y - y_target) > band * abs(step)
    if outside[-1] or not np.all(np.isfinite(y)):
        settling = float("nan")
    else:
        idx = np.flatnonzero(outside)
        settling = float(t[idx[-1] + 1] - t[0]) if idx.size else 0.0
        if t[-1] - (t[0] + settling) < stable_window:
            settling = float("nan")
    stable = bool(np.isfinite(settling))
    return StepMetrics(overshoot, settling, float(y[-1]), stable)
