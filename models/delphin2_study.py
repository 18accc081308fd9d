"""The seed paper's tank study in simulation: Np and R̄ sweeps of the Delphin2 depth step."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.metrics import step_metrics
from mpc_casadi.validation import positive_float, positive_int

from .delphin2_mpc import (
    CONTROL_PERIOD,
    ONBOARD,
    Delphin2Tuning,
    delphin2_controller,
    tank_simulator,
)

DEFAULT_WEIGHTS = tuple(
    float(v) for v in np.round(1.25 * (12.0 / 1.25) ** (np.arange(-2, 7) / 4), 4)
)
"""R̄ = r·I values: log-spaced by (12/1.25)^(1/4) ≈ 1.76, 0.40 … 37.2, containing 1.25 and 12."""


@dataclass(frozen=True)
class StudyConfig:
    """What to sweep and how each tank test is simulated.

    Defaults reproduce the paper: step from the surface to 1 m at 0° pitch, 60 s, Np ∈ {25, 50, 75,
    100}, Nc = 8, R̄ = r·I over :data:`DEFAULT_WEIGHTS`, the 6-state model with thruster lag, plus
    the onboard preset.
    """

    horizons: tuple[int, ...] = (25, 50, 75, 100)
    weights: tuple[float, ...] = DEFAULT_WEIGHTS
    Nc: int = 8
    duration: float = 60.0
    target_depth: float = 1.0
    depth_noise: float = 0.01
    pitch_noise_deg: float = 0.2
    depth_offset: float = 0.0
    seed: int = 0
    include_onboard: bool = True
    fig2: tuple[int, float] = (50, 1.25)
    backend: str = "hildreth"

    def __post_init__(self) -> None:
        for n in self.horizons:
            positive_int(n, "horizon Np")
            if n < self.Nc:
                from mpc_casadi.errors import ValidationError

                raise ValidationError(f"every horizon must be ≥ Nc={self.Nc}, got Np={n}")
        for r in self.weights:
            positive_float(r, "weight r")
        positive_float(self.duration, "duration")
        positive_float(self.target_depth, "target_depth")

    @classmethod
    def quick(cls) -> StudyConfig:
        """A small grid for smoke tests: Np ∈ {25, 50}, r ∈ {1.25, 12}, 40 s, no onboard run."""
        return cls(horizons=(25, 50), weights=(1.25, 12.0), duration=40.0, include_onboard=False)

    @property
    def steps(self) -> int:
        """Number of control periods per test."""
        return round(self.duration / CONTROL_PERIOD)


@dataclass
class StudyResult:
    """Rows of the results table, the run behind the Fig. 2 panel, and the files written."""

    rows: list[dict[str, Any]]
    fig2_run: ClosedLoopResult | None
    files: dict[str, Path] = field(default_factory=dict)


def run_case(tuning: Delphin2Tuning, cfg: StudyConfig) -> tuple[dict[str, Any], ClosedLoopResult]:
    """Simulate one tank test and return its table row and time series."""
    ctrl = delphin2_controller(tuning)
    sim = tank_simulator(
        depth_noise=cfg.depth_noise,
        pitch_noise_deg=cfg.pitch_noise_deg,
        depth_offset=cfg.depth_offset,
        seed=cfg.seed,
        u0=ctrl.u,
    )
    res = run_closed_loop(ctrl, sim, [cfg.target_depth, 0.0], cfg.steps)
    m = step_metrics(res.t, res.y_true[:, 0], 0.0, cfg.target_depth)
    m_meas = step_metrics(res.t, res.y_meas[:, 0] - cfg.depth_offset, 0.0, cfg.target_depth)
    lim = res.limits
    tol = 1e-9
    at_limit = (
        (res.u <= lim["u_min"] + tol)
        | (res.u >= lim["u_max"] - tol)
        | (res.du <= lim["du_min"] + tol)
        | (res.du >= lim["du_max"] - tol)
    )
    row = {
        "preset": "onboard" if tuning == ONBOARD else "paper",
        "states": 6 if tuning.thruster_lag else 4,
        "Np": tuning.Np,
        "Nc": tuning.Nc,
        "r": tuning.r,
        "overshoot_pct": round(m.overshoot_pct, 3),
        "overshoot_measured_pct": round(m_meas.overshoot_pct, 3),
        "settling_s": None if not np.isfinite(m.settling_time) else round(m.settling_time, 2),
        "final_pitch_deg": round(float(np.rad2deg(res.y_true[-1, 1])), 3),
        "max_pitch_deg": round(float(np.rad2deg(np.max(np.abs(res.y_true[:, 1])))), 3),
        "final_depth_m": round(m.final_value, 4),
        "max_iterations": int(res.iterations.max()),
        "hildreth_active_pct": round(100.0 * float(np.mean(res.iterations > 0)), 2),
        "at_limit_pct": round(100.0 * float(np.mean(np.any(at_limit, axis=1))), 2),
        "limit_violations": res.limit_violations(),
        "median_step_us": round(1e6 * float(np.median(res.step_time)), 1),
        "stable": m.stable,
    }
    return row, res


def run_study(
    cfg: StudyConfig | None = None, out_dir: str | Path | None = None, *, progress: bool = True
) -> StudyResult:
    """Run every case of the sweep; with ``out_dir``, write the table (CSV, JSON) and figures."""
    from tqdm import tqdm

    cfg = cfg or StudyConfig()
    cases = [
        Delphin2Tuning(Np=n, Nc=cfg.Nc, r=r, backend=cfg.backend)
        for n in cfg.horizons
        for r in cfg.weights
    ]
    fig2 = Delphin2Tuning(Np=cfg.fig2[0], Nc=cfg.Nc, r=cfg.fig2[1], backend=cfg.backend)
    if fig2 not in cases:
        cases.append(fig2)
    if cfg.include_onboard:
        cases.append(ONBOARD)
    rows, fig2_run = [], None
    for tuning in tqdm(cases, desc="tank tests", unit="run", disable=not progress):
        row, res = run_case(tuning, cfg)
        rows.append(row)
        if tuning == fig2:
            fig2_run = res
    result = StudyResult(rows, fig2_run)
    if out_dir is not None:
        result.files = write_outputs(result, cfg, Path(out_dir))
    return result


def write_outputs(result: StudyResult, cfg: StudyConfig, out: Path) -> dict[str, Path]:
    """Write ``results.csv``, ``results.json`` and the figures into ``out``."""
    from mpc_casadi.plotting import plot_step_response, plot_sweep

    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    rows = result.rows
    files["csv"] = out / "results.csv"
    with files["csv"].open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    files["json"] = out / "results.json"
    files["json"].write_text(json.dumps({"config": asdict(cfg), "rows": rows}, indent=2))
    if result.fig2_run is not None:
        n, r = cfg.fig2
        files["fig2"] = plot_step_response(
            result.fig2_run,
            out / "fig2_step_response.png",
            title=f"Depth step 0 → {cfg.target_depth} m, Np = {n}, R̄ = {r}·I (simulation)",
        )
    sweep = [row for row in rows if row["preset"] == "paper"]
    files["fig3"] = plot_sweep(
        sweep,
        "r",
        "overshoot_pct",
        "Np",
        out / "fig3_overshoot.png",
        ylabel="overshoot [% of step]",
        title="Fig. 3: overshoot",
    )
    settle = [
        dict(row, settling_s=np.nan if row["settling_s"] is None else row["settling_s"])
        for row in sweep
    ]
    files["fig4"] = plot_sweep(
        settle,
        "r",
        "settling_s",
        "Np",
        out / "fig4_settling.png",
        ylabel="settling time to ±10 % [s]",
        title="Fig. 4: settling time",
        only_stable=True,
    )
    files["fig5"] = plot_sweep(
        sweep,
        "r",
        "final_pitch_deg",
        "Np",
        out / "fig5_final_pitch.png",
        ylabel="final pitch [deg]",
        title="Fig. 5: final pitch",
        only_stable=True,
    )
    return files


def format_table(rows: list[dict[str, Any]]) -> str:
    """A fixed-width text table of the main columns."""
    cols = (
        "preset",
        "states",
        "Np",
        "r",
        "overshoot_pct",
        "settling_s",
        "final_pitch_deg",
        "max_iterations",
        "hildreth_active_pct",
        "stable",
    )
    head = " ".join(f"{c:>15}" for c in cols)
    lines = [head, "-" * len(head)]
    for row in rows:
        lines.append(" ".join(f"{'-' if row[c] is None else row[c]!s:>15}" for c in cols))
    return "\n".join(lines)


def claims_summary(rows: list[dict[str, Any]]) -> str:
    """The paper's claims next to what this run measured, one line each."""
    paper = [r for r in rows if r["preset"] == "paper"]
    lines = ["paper claim → this run:"]
    for n in sorted({r["Np"] for r in paper}):
        sel = sorted((r for r in paper if r["Np"] == n), key=lambda r: r["r"])
        stable = [r for r in sel if r["stable"]]
        band = f"r ∈ [{stable[0]['r']:g}, {stable[-1]['r']:g}]" if stable else "none"
        os_ = (
            (
                f", overshoot {min(r['overshoot_pct'] for r in stable):.1f}–"
                f"{max(r['overshoot_pct'] for r in stable):.1f} %"
            )
            if stable
            else ""
        )
        st = [r["settling_s"] for r in stable if r["settling_s"] is not None]
        settle = f", settling {min(st):.1f}–{max(st):.1f} s" if st else ""
        pitch = (
            f", |final pitch| ≤ {max(abs(r['final_pitch_deg']) for r in stable):.2f}°"
            if stable
            else ""
        )
        lines.append(f"  Np = {n:3d}: stable {len(stable)}/{len(sel)} ({band}){os_}{settle}{pitch}")
    lines.append(
        "  (paper: Np = 25 never stable; Np = 50 only in a narrow R̄ band; overshoot ≈ 5 %;"
    )
    lines.append("   shorter Np settles faster; pitch never converged to 0°)")
    return "\n".join(lines)
