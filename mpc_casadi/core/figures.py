"""Headless matplotlib and the shared plot styles (set-points, limits, axis labels with units)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

SETPOINT_STYLE = {"color": "k", "ls": "--", "lw": 1.0}
"""Set-points: black dashed."""
LIMIT_STYLE = {"color": "tab:red", "ls": "-.", "lw": 1.2}
"""Hard limits and tolerances: red dash-dot (never confused with a set-point)."""


def pyplot() -> Any:
    """Return ``matplotlib.pyplot``, switched to the Agg backend unless a file backend is active.

    Figures can then be made and saved on a machine without a display.
    """
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "png"):
        try:
            matplotlib.use("Agg", force=False)
        except (ImportError, ValueError):  # pragma: no cover - interactive backend already active
            pass
    import matplotlib.pyplot as plt

    return plt


def draw_limits(ax: Any, lo: np.ndarray, hi: np.ndarray, data: np.ndarray, label: str) -> None:
    """Draw the finite limits (one legend entry) and set y-limits that show them with a margin."""
    lo, hi = np.atleast_1d(np.asarray(lo, float)), np.atleast_1d(np.asarray(hi, float))
    values = np.unique(np.concatenate([lo[np.isfinite(lo)], hi[np.isfinite(hi)]]))
    for i, v in enumerate(values):
        ax.axhline(v, label=label if i == 0 else None, **LIMIT_STYLE)
    data = np.asarray(data, float)
    finite = data[np.isfinite(data)]
    pts = np.concatenate([finite.ravel(), values])
    if pts.size:
        low, high = float(pts.min()), float(pts.max())
        pad = 0.08 * (high - low) if high > low else 0.5
        ax.set_ylim(low - pad, high + pad)


def axis_label(name: str, unit: str = "") -> str:
    """``"name [unit]"``, or the bare name when the unit is unknown (empty or ``"-"``)."""
    return f"{name} [{unit}]" if unit and unit != "-" else name


def names_or_default(names: Sequence[str], n: int, prefix: str) -> tuple[str, ...]:
    """``names`` when it has ``n`` entries, else ``prefix0 … prefix{n-1}``."""
    names = tuple(names or ())
    return names if len(names) == n else tuple(f"{prefix}{i}" for i in range(n))
