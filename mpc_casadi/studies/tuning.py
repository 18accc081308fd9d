"""Tuning assistant: tunings that meet a step-response spec across an uncertain plant set."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.validation import positive_float, positive_int
from mpc_casadi.studies.plant import linearised_plant, plant_parameters
from mpc_casadi.studies.poles import spectral_radius
from mpc_casadi.studies.runner import TUNING_KEYS, build_controller
from mpc_casadi.studies.spec import DEFAULTS, PRESETS


@dataclass(frozen=True)
class TuningSpec:
    """What a tuning must achieve on every plant of the uncertain set.

    Overshoot ≤ ``max_overshoot_pct`` (% of the step), settling to ±10 % within
    ``max_settling_s``, at most ``max_rate_reversals`` rate-limit reversals (chatter), stable; the
    plant set is the ``points``×``points`` grid of buoyancy × mass scales over the given ranges.
    """

    max_overshoot_pct: float = 5.0
    max_settling_s: float = 20.0
    max_rate_reversals: int = 0
    buoyancy: tuple[float, float] = (0.5, 1.5)
    mass: tuple[float, float] = (0.8, 1.2)
    points: int = 3

    def __post_init__(self) -> None:
        positive_float(self.max_overshoot_pct, "max_overshoot_pct", allow_zero=True)
        positive_float(self.max_settling_s, "max_settling_s")
        positive_int(self.max_rate_reversals, "max_rate_reversals", minimum=0)
        positive_int(self.points, "points", minimum=2)
        for name in ("buoyancy", "mass"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi:
                raise ValidationError(f"{name} range must satisfy 0 < low ≤ high, got {(lo, hi)}")

    def plant_set(self) -> list[dict[str, float]]:
        """The uncertain plants as study parameters (``buoyancy_scale``, ``mass_scale``)."""
        bs = np.linspace(*self.buoyancy, self.points)
        ms = np.linspace(*self.mass, self.points)
        return [
            {"buoyancy_scale": float(round(b, 6)), "mass_scale": float(round(m, 6))}
            for b, m in itertools.product(bs, ms)
        ]


def _linear_plant(buoyancy_scale: float, mass_scale: float) -> LinearModel:
    p = plant_parameters({"buoyancy_scale": buoyancy_scale, "mass_scale": mass_scale})
    return linearised_plant(p)


def screen_by_poles(
    candidates: Sequence[Mapping[str, Any]],
    plants: Sequence[Mapping[str, float]],
    *,
    preset: str = "onboard",
    margin: float = 0.0,
) -> Any:
    """Unconstrained closed-loop spectral radius of each candidate on each plant.

    The plant is the exact linearisation of the nonlinear vehicle (6 states, thruster lag) at
    hover for each ``(buoyancy_scale, mass_scale)``; the controller keeps its nominal model and
    observer (:func:`~mpc_casadi.studies.poles.closed_loop_matrix`). Returns a DataFrame with
    one row per candidate: its parameters, ``worst_radius`` and ``pole_stable``
    (``worst_radius < 1 − margin``). The test is necessary, not sufficient: constraints and the
    nonlinear plant can still destabilise a candidate that passes.
    """
    import pandas as pd

    rows = []
    for cand in candidates:
        params = DEFAULTS | PRESETS[preset] | dict(cand)
        ctrl = build_controller(params)
        radii = [
            spectral_radius(ctrl, _linear_plant(pl["buoyancy_scale"], pl["mass_scale"]))
            for pl in plants
        ]
        worst = float(max(radii))
        rows.append(dict(cand) | {"worst_radius": worst, "pole_stable": worst < 1.0 - margin})
    return pd.DataFrame(rows)


def assess(table: Any, spec: TuningSpec, keys: Sequence[str] | None = None) -> Any:
    """Worst case of each tuning over the plants of a study table, and whether it meets spec.

    ``keys``: the columns that identify a tuning (default: the tuning parameters present).
    Returns one row per tuning with ``worst_overshoot_pct``, ``worst_settling_s`` (inf if any
    plant never settled), ``all_stable``, ``worst_rate_reversals``, ``worst_final_pitch_deg``,
    ``failed`` (cases with an error), ``n_plants`` and ``meets_spec``.
    """
    keys = [k for k in (keys or TUNING_KEYS) if k in table.columns]
    if not keys:
        raise ValidationError("the table has no tuning columns to group by")
    t = table.copy()
    t["_settle"] = t["settling_s"].astype(float).fillna(np.inf)
    t["_failed"] = t["error"].fillna("") != ""
    t["_stable"] = t["stable"].fillna(False).astype(bool) & ~t["_failed"]
    t["_abs_pitch"] = t["final_pitch_deg"].astype(float).abs()
    g = t.groupby(keys, dropna=False)
    out = g.agg(
        worst_overshoot_pct=("overshoot_pct", "max"),
        worst_settling_s=("_settle", "max"),
        all_stable=("_stable", "all"),
        worst_rate_reversals=("rate_reversals", "max"),
        worst_final_pitch_deg=("_abs_pitch", "max"),
        failed=("_failed", "sum"),
        n_plants=("case_id", "count"),
    ).reset_index()
    out["meets_spec"] = (
        out["all_stable"]
        & (out["failed"] == 0)
        & (out["worst_overshoot_pct"] <= spec.max_overshoot_pct)
        & (out["worst_settling_s"] <= spec.max_settling_s)
        & (out["worst_rate_reversals"] <= spec.max_rate_reversals)
    )
    return out


def pareto_front(frame: Any, objectives: Sequence[str]) -> np.ndarray:
    """Boolean mask of the rows not dominated in ``objectives`` (all minimised)."""
    v = frame[list(objectives)].to_numpy(float)
    n = v.shape[0]
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        if not np.all(np.isfinite(v[i])):
            keep[i] = False
            continue
        dominated = np.all(v <= v[i], axis=1) & np.any(v < v[i], axis=1)
        keep[i] = not np.any(dominated)
    return keep


def plot_pareto(
    assessed: Any,
    path: str | Path,
    spec: TuningSpec,
    *,
    x: str = "worst_settling_s",
    y: str = "worst_overshoot_pct",
    label_keys: Sequence[str] = ("Np", "r", "q_pitch"),
    highlight: Mapping[str, Mapping[str, Any]] | None = None,
    title: str = "",
) -> Path:
    """Worst-case overshoot against worst-case settling of every tuning, front and spec marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = assessed[np.isfinite(assessed[x].astype(float)) & assessed["all_stable"]]
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    ok = a["meets_spec"].to_numpy(bool)
    ax.scatter(a[x][~ok], a[y][~ok], c="0.6", s=18, label="stable everywhere, misses spec")
    ax.scatter(a[x][ok], a[y][ok], c="tab:green", s=28, label="meets spec")
    front = a[pareto_front(a, (x, y))].sort_values(x)
    ax.plot(front[x], front[y], "-o", color="tab:blue", mfc="none", ms=9, label="Pareto front")
    for _, r in front.iterrows():
        ax.annotate(
            ", ".join(f"{k}={r[k]:g}" for k in label_keys if k in r and np.isfinite(r[k])),
            (r[x], r[y]), xytext=(4, 4), textcoords="offset points", fontsize=7,
        )
    for n_mark, (name, sel) in enumerate((highlight or {}).items()):
        m = np.ones(len(assessed), dtype=bool)
        for k, v in sel.items():
            m &= np.isclose(assessed[k].astype(float), float(v))
        if m.any():
            r = assessed[m].iloc[0]
            xv = r[x] if np.isfinite(r[x]) else ax.get_xlim()[1]
            ax.plot(xv, r[y], marker="*", ms=16, color="red", ls="none")
            ax.annotate(name, (xv, r[y]), xytext=(6, -12 - 11 * n_mark), textcoords="offset points",
                        color="red", weight="bold", fontsize=8)
    ax.axvline(spec.max_settling_s, color="k", ls=":", lw=1)
    ax.axhline(spec.max_overshoot_pct, color="k", ls=":", lw=1, label="spec limits")
    ax.set_xlabel("worst-case settling time over the plant set [s]")
    ax.set_ylabel("worst-case overshoot over the plant set [% of step]")
    ax.set_title(title or "Tunings across the uncertain plant set")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
