"""Plots of closed-loop runs and parameter sweeps (matplotlib, headless-safe)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .closed_loop import ClosedLoopResult


def _pyplot() -> Any:
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "png"):
        try:
            matplotlib.use("Agg", force=False)
        except (ImportError, ValueError):  # pragma: no cover - interactive backend already active
            pass
    import matplotlib.pyplot as plt

    return plt


def plot_step_response(
    result: ClosedLoopResult,
    path: str | Path,
    *,
    title: str = "",
    output_labels: Sequence[str] = ("depth [m]", "pitch [deg]"),
    output_scale: Sequence[float] = (1.0, 180.0 / np.pi),
    input_labels: Sequence[str] = ("front", "rear"),
) -> Path:
    """Five-panel figure in the style of the seed paper's Fig. 2.

    Panels: outputs with set-points (one panel each), inputs with amplitude limits, input changes
    with rate limits, and solver iterations per step.
    """
    plt = _pyplot()
    ny = result.y_true.shape[1]
    fig, axes = plt.subplots(ny + 3, 1, figsize=(8, 2.0 * (ny + 3)), sharex=True)
    t = result.t
    for i in range(ny):
        ax = axes[i]
        s = output_scale[i] if i < len(output_scale) else 1.0
        ax.plot(t, result.y_meas[:, i] * s, color="0.7", lw=0.8, label="measured")
        ax.plot(t, result.y_true[:, i] * s, lw=1.5, label="true")
        ax.plot(t, result.r[:, i] * s, "k--", lw=1.0, label="set-point")
        ax.set_ylabel(output_labels[i] if i < len(output_labels) else f"y{i}")
        ax.legend(loc="best", fontsize=7)
        ax.grid(alpha=0.3)
    if ny and output_labels and "depth" in output_labels[0]:
        axes[0].invert_yaxis()
    lim = result.limits
    ax = axes[ny]
    for j in range(result.u.shape[1]):
        ax.step(
            t,
            result.u[:, j],
            where="post",
            label=f"{input_labels[j] if j < len(input_labels) else j}",
        )
    for key in ("u_min", "u_max"):
        for v in np.unique(lim[key][np.isfinite(lim[key])]):
            ax.axhline(v, color="k", ls="--", lw=0.8)
    ax.set_ylabel("thrust demand [N]")
    ax.legend(loc="best", fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[ny + 1]
    for j in range(result.du.shape[1]):
        ax.step(t, result.du[:, j], where="post")
    for key in ("du_min", "du_max"):
        for v in np.unique(lim[key][np.isfinite(lim[key])]):
            ax.axhline(v, color="k", ls="--", lw=0.8)
    ax.set_ylabel("Δthrust [N]")
    ax.grid(alpha=0.3)
    ax = axes[ny + 2]
    ax.step(t, result.iterations, where="post")
    ax.set_ylabel("solver iterations")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_sweep(
    rows: Sequence[dict[str, Any]],
    x_key: str,
    y_key: str,
    group_key: str,
    path: str | Path,
    *,
    ylabel: str,
    xlabel: str = "R̄ weight r",
    title: str = "",
    only_stable: bool = False,
    logx: bool = True,
) -> Path:
    """One line per group (e.g. Np) of ``y_key`` against ``x_key``; unstable runs drawn hollow."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    markers = ["*", "o", "s", "^", "v", "D"]
    groups = sorted({r[group_key] for r in rows})
    for gi, g in enumerate(groups):
        sel = sorted((r for r in rows if r[group_key] == g), key=lambda r: r[x_key])
        xs = np.array([r[x_key] for r in sel], dtype=float)
        ys = np.array([r[y_key] for r in sel], dtype=float)
        stable = np.array([bool(r["stable"]) for r in sel])
        if only_stable:
            ys = np.where(stable, ys, np.nan)
        (line,) = ax.plot(xs, ys, marker=markers[gi % len(markers)], label=f"{group_key}={g}")
        if not only_stable and np.any(~stable):
            ax.plot(xs[~stable], ys[~stable], ls="none", marker="x", ms=9, color=line.get_color())
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, title="x = unstable" if not only_stable else "stable runs only")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
