"""Robustness maps: heat maps of a study's metrics over two swept parameters."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError

METRIC_LABELS = {
    "overshoot_pct": "overshoot [% of step]",
    "settling_s": "settling time to ±10 % [s]",
    "stable": "stable (settled and stayed)",
    "final_pitch_deg": "final pitch [deg]",
    "max_pitch_deg": "max |pitch| [deg]",
    "at_limit_pct": "samples at a thrust limit [%]",
    "rate_reversals": "rate-limit reversals [-]",
}


def pivot(table: Any, x: str, y: str, value: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(xs, ys, Z)`` with ``Z[i, j]`` the mean of ``value`` at ``y = ys[i]``, ``x = xs[j]``.

    Failed cases (``error`` set) count as NaN. Raises :class:`ValidationError` for a missing
    column.
    """
    for col in (x, y, value):
        if col not in table.columns:
            raise ValidationError(f"column {col!r} is not in the study table")
    t = table.copy()
    vals = t[value].astype(float)
    if "error" in t.columns:
        vals[t["error"].fillna("") != ""] = np.nan
    t = t.assign(_v=vals)
    grid = t.pivot_table(index=y, columns=x, values="_v", aggfunc="mean", dropna=False)
    return grid.columns.to_numpy(float), grid.index.to_numpy(float), grid.to_numpy(float)


def plot_maps(
    table: Any,
    x: str,
    y: str,
    path: str | Path,
    *,
    metrics: Sequence[str] = ("overshoot_pct", "settling_s", "stable"),
    marks: Mapping[str, tuple[float, float]] | None = None,
    xlabel: str | None = None,
    ylabel: str | None = None,
    title: str = "",
) -> Path:
    """One heat map per metric over ``x`` × ``y``; ``marks`` labels points (e.g. paper cases).

    Unstable cases are hatched out of the overshoot and settling maps (grey: never settled).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 4.4), squeeze=False)
    for ax, metric in zip(axes[0], metrics, strict=True):
        xs, ys, Z = pivot(table, x, y, metric)
        cmap = plt.get_cmap("RdYlGn" if metric == "stable" else "viridis").with_extremes(
            bad="0.75"
        )
        kw: dict[str, Any] = {"vmin": 0.0, "vmax": 1.0} if metric == "stable" else {}
        im = ax.pcolormesh(_edges(xs), _edges(ys), np.ma.masked_invalid(Z), cmap=cmap,
                           shading="flat", **kw)
        for i, yv in enumerate(ys):
            for j, xv in enumerate(xs):
                v = Z[i, j]
                text = "–" if not np.isfinite(v) else (f"{v:.0%}" if metric == "stable"
                                                        else f"{v:.3g}")
                ax.text(xv, yv, text, ha="center", va="center", fontsize=7, color="w")
        fig.colorbar(im, ax=ax, label=METRIC_LABELS.get(metric, metric))
        for label, (mx, my) in (marks or {}).items():
            ax.plot(mx, my, marker="*", ms=16, mfc="none", mec="red", mew=1.8)
            ax.annotate(label, (mx, my), xytext=(6, 6), textcoords="offset points",
                        color="red", fontsize=8, weight="bold")
        ax.set_xlabel(xlabel or x)
        ax.set_ylabel(ylabel or y)
        name = METRIC_LABELS.get(metric, metric).split(" [")[0]
        ax.set_title(name + " (grey: never settled)" if metric == "settling_s" else name)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _edges(v: np.ndarray) -> np.ndarray:
    """Cell edges around sorted centres (half-way between neighbours)."""
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = (v[1:] + v[:-1]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])
