"""Plots of closed-loop runs and parameter sweeps (matplotlib, headless-safe)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.figures import LIMIT_STYLE as LIMIT_STYLE  # re-exported for callers
from mpc_casadi.core.figures import SETPOINT_STYLE
from mpc_casadi.core.figures import draw_limits as _limit_lines
from mpc_casadi.core.figures import pyplot as _pyplot
from mpc_casadi.sim.closed_loop import ClosedLoopResult

UNSTABLE_MARKER = {"marker": "x", "ms": 9, "mew": 1.6, "ls": "none"}
NOT_REACHED_MARKER = {"marker": "o", "ms": 8, "mfc": "none", "mew": 1.6, "ls": "none"}
SWEEP_MARKERS = ("*", "o", "s", "^", "v", "D")


def _save(fig: Any, path: str | Path) -> Path:
    plt = _pyplot()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def step_response_figure(
    result: ClosedLoopResult,
    *,
    title: str = "",
    output_labels: Sequence[str] = ("depth [m]", "pitch [deg]"),
    output_scale: Sequence[float] = (1.0, 180.0 / np.pi),
    input_labels: Sequence[str] = ("front", "rear"),
    input_unit: str = "N",
    input_name: str = "thrust",
) -> Any:
    """Five-panel figure in the style of the seed paper's Fig. 2, returned as a Figure.

    Panels: outputs with set-points (black dashed), inputs with their amplitude limits (red
    dash-dot, in the legend), input changes per control period with the rate limits, and solver
    iterations per step. The y-range of every limited panel includes its limits with a margin,
    so a limit is never hidden on the frame.
    """
    plt = _pyplot()
    ny, nu = result.y_true.shape[1], result.u.shape[1]
    fig, axes = plt.subplots(ny + 3, 1, figsize=(8, 2.0 * (ny + 3)), sharex=True)
    t = result.t
    dt = float(t[1] - t[0]) if t.size > 1 else float("nan")
    names = [input_labels[j] if j < len(input_labels) else f"u{j}" for j in range(nu)]
    for i in range(ny):
        ax = axes[i]
        s = output_scale[i] if i < len(output_scale) else 1.0
        ax.plot(t, result.y_meas[:, i] * s, color="0.7", lw=0.8, label="measured")
        ax.plot(t, result.y_true[:, i] * s, lw=1.5, label="true")
        ax.plot(t, result.r[:, i] * s, label="set-point", **SETPOINT_STYLE)
        ax.set_ylabel(output_labels[i] if i < len(output_labels) else f"y{i}")
        ax.legend(loc="best", fontsize=7)
        ax.grid(alpha=0.3)
    if ny and output_labels and "depth" in output_labels[0]:
        axes[0].invert_yaxis()
    lim = result.limits
    ax = axes[ny]
    for j in range(nu):
        ax.step(t, result.u[:, j], where="post", label=names[j])
    _limit_lines(ax, lim["u_min"], lim["u_max"], result.u, "limits (min, max)")
    ax.set_ylabel(f"{input_name} demand [{input_unit}]")
    ax.legend(loc="upper right", bbox_to_anchor=(1.0, 0.9), fontsize=7, ncol=3)
    ax.grid(alpha=0.3)
    ax = axes[ny + 1]
    for j in range(nu):
        ax.step(t, result.du[:, j], where="post", label=f"Δ {names[j]}")
    _limit_lines(ax, lim["du_min"], lim["du_max"], result.du, "rate limits (min, max)")
    ax.set_ylabel(f"Δ{input_name} [{input_unit}/step]")
    ax.legend(
        loc="upper right",
        bbox_to_anchor=(1.0, 0.9),
        fontsize=7,
        ncol=3,
        title=f"change per {dt:g} s step",
        title_fontsize=7,
    )
    ax.grid(alpha=0.3)
    ax = axes[ny + 2]
    ax.step(t, result.iterations, where="post")
    ax.set_ylabel("solver iterations")
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_step_response(result: ClosedLoopResult, path: str | Path, **kwargs: Any) -> Path:
    """Write :func:`step_response_figure` to ``path`` (PNG by suffix) and return the path."""
    return _save(step_response_figure(result, **kwargs), path)


def sweep_figure(
    rows: Sequence[dict[str, Any]],
    x_key: str,
    y_key: str,
    group_key: str,
    *,
    ylabel: str,
    xlabel: str = "Δu weight R̄ (du_weight)",
    title: str = "",
    only_stable: bool = False,
    logx: bool = True,
    reached: Callable[[dict[str, Any]], bool] | None = None,
    not_reached_label: str = "did not reach the target",
    straddle_key: str | None = None,
    straddle_level: float = 10.0,
    straddle_label: str = "",
    reference: tuple[float, str] | None = None,
    note: str = "",
) -> Any:
    """One line per group (e.g. Np) of ``y_key`` against ``x_key``, returned as a Figure.

    - Unstable runs (``row["stable"]`` False) get a cross and one legend entry; with
      ``only_stable`` they are left out, and a group left without data gets no legend entry
      (the figure's footnote names it).
    - With ``reached``, runs for which ``reached(row)`` is False are not drawn at their value
      (e.g. an overshoot of 0 % that only means "never got there"): they appear as hollow
      markers in a grey strip below the axis, labelled ``not_reached_label`` in the legend.
    - With ``straddle_key``, a segment whose two runs lie on opposite sides of
      ``straddle_level`` in that key (e.g. the overshoot against the ±10 % band of the settling
      time) is marked with a hollow diamond at its midpoint, labelled ``straddle_label``.
    - ``reference=(value, label)`` draws a target line (set-point style) with that label.

    Groups keep the same colour and marker in every figure (by their sorted position).
    """
    plt = _pyplot()
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(9, 4.6))
    groups = sorted({r[group_key] for r in rows})
    handles, empty, missing_pts, jumps, drawn = [], [], [], [], []
    for gi, g in enumerate(groups):
        sel = sorted((r for r in rows if r[group_key] == g), key=lambda r: r[x_key])
        xs = np.array([r[x_key] for r in sel], dtype=float)
        ys = np.array([np.nan if r[y_key] is None else r[y_key] for r in sel], dtype=float)
        stable = np.array([bool(r["stable"]) for r in sel])
        ok = np.array([True if reached is None else bool(reached(r)) for r in sel])
        shown = np.where(ok & (stable | (not only_stable)), ys, np.nan)
        if not np.any(np.isfinite(shown)) and not np.any(~ok):
            empty.append(g)
            continue
        marker = SWEEP_MARKERS[gi % len(SWEEP_MARKERS)]
        color = f"C{gi % 10}"  # a group keeps its colour and marker in every sweep figure
        (line,) = ax.plot(xs, shown, marker=marker, color=color, label=f"{group_key} = {g}")
        handles.append(line)
        drawn.append(shown[np.isfinite(shown)])
        bad = ~stable & np.isfinite(shown)
        if np.any(bad):
            ax.plot(xs[bad], shown[bad], color=color, **UNSTABLE_MARKER)
        if np.any(~ok):
            missing_pts.append((xs[~ok], color))
        if straddle_key is not None:
            lvl = np.array([np.nan if r[straddle_key] is None else r[straddle_key] for r in sel])
            for k in range(len(sel) - 1):
                pair = shown[k : k + 2]
                if (
                    np.all(np.isfinite(pair))
                    and (lvl[k] - straddle_level) * (lvl[k + 1] - straddle_level) < 0
                ):
                    xm = float(np.sqrt(xs[k] * xs[k + 1]) if logx else 0.5 * (xs[k] + xs[k + 1]))
                    jumps.append((xm, float(np.mean(pair)), color, g, xs[k], xs[k + 1]))
    if logx:
        ax.set_xscale("log")
    if reference is not None:
        handles.append(ax.axhline(reference[0], label=reference[1], **SETPOINT_STYLE))
    if not only_stable and any(not r["stable"] for r in rows):
        handles.append(
            Line2D([], [], color="k", label="unstable (never settled in ±10 %)", **UNSTABLE_MARKER)
        )
    if missing_pts:
        values = np.concatenate([*drawn, [0.0]])
        top, bottom = max(float(values.max()), 1.0), float(values.min())
        span = top - bottom
        strip = bottom - 0.09 * span
        ax.axhspan(bottom - 0.14 * span, bottom - 0.04 * span, color="0.92", zorder=0)
        for xm, color in missing_pts:
            ax.plot(xm, np.full(xm.shape, strip), color=color, **NOT_REACHED_MARKER)
        ax.set_ylim(bottom - 0.14 * span, top + 0.06 * span)
        ticks = [t for t in ax.get_yticks() if bottom - 1e-9 <= t <= top + 0.06 * span]
        ax.set_yticks(ticks)  # no value ticks inside the "did not reach" strip
        handles.append(Line2D([], [], color="k", label=not_reached_label, **NOT_REACHED_MARKER))
    if jumps:
        for xm, ym, color, *_ in jumps:
            ax.plot([xm], [ym], marker="D", ms=7, mfc="none", mec=color, mew=1.5, ls="none")
        handles.append(
            Line2D(
                [],
                [],
                color="k",
                marker="D",
                mfc="none",
                ls="none",
                label=straddle_label or f"{straddle_key} crosses {straddle_level:g}",
            )
        )
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(
        handles=handles,
        fontsize=8,
        title="stable runs only" if only_stable else None,
        title_fontsize=8,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
    )
    foot = [note] if note else []
    if empty:
        why = "no stable run" if only_stable else "no data"
        foot.append("not shown: " + ", ".join(f"{group_key} = {g}" for g in empty) + f" ({why})")
    if foot:
        fig.text(0.01, 0.01, "\n".join(foot), fontsize=7.5, ha="left", va="bottom")
    if title:
        ax.set_title(title)
    foot_lines = sum(f.count("\n") + 1 for f in foot)
    fig.tight_layout(rect=(0, 0.035 * foot_lines + (0.01 if foot else 0.0), 1, 1))
    return fig


def plot_sweep(
    rows: Sequence[dict[str, Any]],
    x_key: str,
    y_key: str,
    group_key: str,
    path: str | Path,
    **kwargs: Any,
) -> Path:
    """Write :func:`sweep_figure` to ``path`` and return the path (keywords as there)."""
    return _save(sweep_figure(rows, x_key, y_key, group_key, **kwargs), path)
