"""Screening defaults derived from the problem: innovation gate and plausibility ranges.

The rule (used when a :class:`~mpc_casadi.FallbackSettings` field is left at ``None``):

* the **output scale** ``s_j`` of output ``j`` is the largest ``|Δy_j|`` that the full input
  span (``u_max − u_min`` of every input together, worst signs) produces within the prediction
  horizon ``Np`` from rest, on the model linearised at its operating point:
  ``s_j = max_{k ≤ Np} Σ_i |S_k[j, i]|·(u_max,i − u_min,i)`` with the step response
  ``S_k = C Σ_{l<k} A^l B``;
* the **innovation gate** is ``max_innovation_j = s_j``: a reading further from the prediction
  than the inputs could move the output over the whole horizon is a jump (a fault), not motion;
* the **plausibility ranges** of readings and of set-points are ``y_op,j ± RANGE_FACTOR·s_j``
  (``RANGE_FACTOR = 20``).

Where ``s_j`` cannot be derived (an input without finite amplitude limits drives output ``j``,
``s_j`` is 0 or not finite) the constants of earlier releases are used: gate
:data:`LEGACY_GATE`, range ±:data:`~mpc_casadi.shell.fallback.DEFAULT_PLAUSIBLE_MAGNITUDE`. A
derived value never exceeds them. Every value can be set explicitly instead (a scalar or one per
output; ``max_innovation=inf`` disables the gate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RANGE_FACTOR = 20.0
"""Plausibility half-range as a multiple of the output scale."""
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


def output_scale(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, u_min: np.ndarray, u_max: np.ndarray, Np: int
) -> np.ndarray:
    """``s_j`` of the module rule (NaN where it cannot be derived), for a discrete (A, B, C)."""
    span = np.asarray(u_max, dtype=float) - np.asarray(u_min, dtype=float)
    ny = C.shape[0]
    acc = np.zeros_like(B, dtype=float)
    Ak_B = np.asarray(B, dtype=float)
    reach = np.zeros(ny)
    affected = np.zeros((ny, B.shape[1]), dtype=bool)
    finite_span = np.where(np.isfinite(span), span, 0.0)
    with np.errstate(all="ignore"):
        for _ in range(int(Np)):
            acc = acc + Ak_B
            Ak_B = A @ Ak_B
            S = np.abs(C @ acc)
            affected |= S > 0
            reach = np.maximum(reach, S @ finite_span)
    bad = np.any(affected & ~np.isfinite(span)[None, :], axis=1) | ~np.isfinite(reach)
    return np.where(bad | ~(reach > 0), np.nan, reach)


def derived_gate_and_range(
    scale: np.ndarray, y_op: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The gate and the plausibility range ``(gate, lo, hi)`` of the module rule."""
    ok = np.isfinite(scale) & np.isfinite(y_op)
    s = np.where(ok, scale, 0.0)
    gate = np.where(ok, np.minimum(s, LEGACY_GATE), LEGACY_GATE)
    half = np.minimum(RANGE_FACTOR * s, LEGACY_RANGE)
    centre = np.where(ok, y_op, 0.0)
    lo = np.where(ok, np.maximum(centre - half, -LEGACY_RANGE), -LEGACY_RANGE)
    hi = np.where(ok, np.minimum(centre + half, LEGACY_RANGE), LEGACY_RANGE)
    return gate, lo, hi


__all__ = [
    "LEGACY_GATE", "LEGACY_RANGE", "RANGE_FACTOR", "ScreeningLimits", "derived_gate_and_range",
    "output_scale",
]
