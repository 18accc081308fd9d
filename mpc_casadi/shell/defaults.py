"""Screening defaults derived from the problem: innovation gate and plausibility ranges.

The rule (used when a :class:`~mpc_casadi.FallbackSettings` field is left at ``None``), on the
model linearised at its operating point and discretised with the control period:

* the **reach** ``s_j(k)`` of output ``j`` in ``k`` periods is the largest ``|Δy_j|`` that the
  full input span (``u_max − u_min`` of every input together, worst signs) produces within
  ``k`` periods from rest: ``s_j(k) = max_{l ≤ k} Σ_i |S_l[j, i]|·(u_max,i − u_min,i)`` with
  the step response ``S_l = C Σ_{m<l} A^m B``;
* the **innovation gate** is ``max_innovation_j = s_j(GATE_PERIODS)`` (50 periods): a reading
  further from the prediction than the inputs could move the output in 50 periods is a jump
  (a fault), not motion;
* the **plausibility ranges** of readings and of set-points are
  ``y_op,j ± s_j(RANGE_PERIODS)`` (1000 periods): a value the inputs could not reach from the
  operating point in 1000 periods is not a reading (nor a demand) to act on.

For Delphin2 (0.7–10 N on each thruster, 0.1 s) this gives a gate of 1.1–1.2 m in depth and
1.2 rad in pitch, and ranges of ±183 m (linear model of the paper) to ±486 m (NMPC) in depth
and ±3.1–3.2 rad in pitch. Where ``s_j`` cannot be derived (an input without finite amplitude
limits drives output ``j``, or ``s_j`` is 0 or not finite) the constants of earlier releases
are used: gate :data:`LEGACY_GATE`, range ±:data:`LEGACY_RANGE`. A derived value never exceeds
them. Every value can be set explicitly instead (a scalar or one per output;
``max_innovation=inf`` disables the gate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GATE_PERIODS = 50
"""Periods of the gate's reach."""
RANGE_PERIODS = 1000
"""Periods of the plausibility range's reach."""
LEGACY_GATE = 1e3
"""The constant gate of earlier releases (output units); the cap of a derived gate."""
LEGACY_RANGE = 1e6
"""The constant plausibility half-range of earlier releases; the cap of a derived range."""


@dataclass(frozen=True)
class ScreeningLimits:
    """Resolved per-output gate and plausibility ranges of one controller (after the rule)."""

    gate: np.ndarray | None
    output_min: np.ndarray
    output_max: np.ndarray
    setpoint_valid_min: np.ndarray
    setpoint_valid_max: np.ndarray
    setpoint_min: np.ndarray
    setpoint_max: np.ndarray


def output_reach(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, u_min: np.ndarray, u_max: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(s(GATE_PERIODS), s(RANGE_PERIODS))`` of the module rule (NaN: cannot be derived)."""
    span = np.asarray(u_max, dtype=float) - np.asarray(u_min, dtype=float)
    ny = C.shape[0]
    acc = np.zeros(np.shape(B), dtype=float)
    Ak_B = np.asarray(B, dtype=float)
    reach = np.zeros(ny)
    gate = reach
    affected = np.zeros((ny, acc.shape[1]), dtype=bool)
    finite_span = np.where(np.isfinite(span), span, 0.0)
    with np.errstate(all="ignore"):
        for k in range(1, RANGE_PERIODS + 1):
            acc = acc + Ak_B
            Ak_B = A @ Ak_B
            S = np.abs(C @ acc)
            affected |= S > 0
            reach = np.maximum(reach, S @ finite_span)
            if k == GATE_PERIODS:
                gate = reach
            if not np.all(np.isfinite(reach)):
                break
    bad = np.any(affected & ~np.isfinite(span)[None, :], axis=1)
    return (
        np.where(bad | ~(gate > 0) | ~np.isfinite(gate), np.nan, gate),
        np.where(bad | ~(reach > 0) | ~np.isfinite(reach), np.nan, reach),
    )


def derived_gate_and_range(
    reach: tuple[np.ndarray, np.ndarray], y_op: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gate and the plausibility range ``(gate, lo, hi)`` of the module rule."""
    gate_reach, range_reach = reach
    y_op = np.asarray(y_op, dtype=float)
    ok_g = np.isfinite(gate_reach)
    gate = np.where(ok_g, np.minimum(np.where(ok_g, gate_reach, 0.0), LEGACY_GATE), LEGACY_GATE)
    ok = np.isfinite(range_reach) & np.isfinite(y_op)
    half = np.minimum(np.where(ok, np.maximum(range_reach, gate), 0.0), LEGACY_RANGE)
    centre = np.where(ok, y_op, 0.0)
    lo = np.where(ok, np.maximum(centre - half, -LEGACY_RANGE), -LEGACY_RANGE)
    hi = np.where(ok, np.minimum(centre + half, LEGACY_RANGE), LEGACY_RANGE)
    return gate, lo, hi


__all__ = [
    "GATE_PERIODS", "LEGACY_GATE", "LEGACY_RANGE", "RANGE_PERIODS", "ScreeningLimits",
    "derived_gate_and_range", "output_reach",
]
