"""Step-response metrics exactly as the seed paper defines them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ValidationError


@dataclass(frozen=True)
class StepMetrics:
    """Overshoot (% of the step), settling time (s, NaN if never settled), final value, stability."""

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
    stable_window: float = 10.0,
    stable_band: float = 0.10,
) -> StepMetrics:
    """Metrics of a step response from ``y_start`` to ``y_target``.

    - overshoot: ``max(0, max over the run of (y − target)·sign(step)) / |step| · 100``;
    - settling time: the time, counted from the start, at which ``y`` enters and then stays within
      ``±band·|step|`` of the target until the end of the run (NaN when it never does);
    - stable: the response settled and, over the last ``stable_window`` seconds, stays within
      ``±stable_band·|step|`` (an oscillation about the set-point is unstable in the paper's sense).
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.ndim != 1 or t.size < 2:
        raise ValidationError(
            f"t and y must be 1-D of equal length ≥ 2, got {t.shape} and {y.shape}"
        )
    step = y_target - y_start
    if step == 0:
        raise ValidationError("the step size y_target − y_start must be non-zero")
    s = np.sign(step)
    err = (y - y_target) * s
    overshoot = max(0.0, float(np.max(err))) / abs(step) * 100.0
    outside = np.abs(y - y_target) > band * abs(step)
    if outside[-1]:
        settling = float("nan")
    else:
        idx = np.flatnonzero(outside)
        settling = float(t[idx[-1] + 1] - t[0]) if idx.size else 0.0
    tail = t >= t[-1] - stable_window
    stable = bool(np.isfinite(settling)) and bool(
        np.all(np.abs(y[tail] - y_target) <= stable_band * abs(step))
    )
    if not np.all(np.isfinite(y)):
        stable = False
    return StepMetrics(overshoot, settling, float(y[-1]), stable)
