"""The seed paper's tank study in simulation: Np and R̄ sweeps of the Delphin2 depth step."""

from __future__ import annotations

import csv
import itertools
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.validation import positive_float, positive_int
from mpc_casadi.delphin2.presets import (
    CONTROL_PERIOD,
    ONBOARD,
    Delphin2Tuning,
    delphin2_controller,
    tank_simulator,
)
from mpc_casadi.sim.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.sim.metrics import step_metrics

SETTLING_BAND = 0.10
"""The paper's settling band: ±10 % of the step."""
PITCH_CONVERGED_DEG = 0.5
"""A final pitch within ±0.5° (2.5 σ of the simulated compass noise) counts as converged to 0°."""
WIDE_BAND_FRACTION = 0.75
"""A horizon is "stable over a wide R̄ band" when at least 75 % of the swept R̄ values are stable."""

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
                from mpc_casadi.core.errors import ValidationError

                raise ValidationError(f"every horizon must be ≥ Nc={self.Nc}, got Np={n}")
        for r in self.weights:
            positive_float(r, "weight r")
        positive_float(self.duration, "duration")
        positive_float(self.target_depth, "target_depth")

    @classmethod
    def quick(cls) -> StudyConfig:
        """A small grid for smoke tests: Np ∈ {25, 50}, R̄ ∈ {1.25, 12}, 40 s, no onboard run."""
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
        "du_weight": tuning.r,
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
    from mpc_casadi.sim.plotting import plot_step_response, plot_sweep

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
        "du_weight",
        "overshoot_pct",
        "Np",
        out / "fig3_overshoot.png",
        ylabel="overshoot [% of step]",
        title="Fig. 3: overshoot of the 1 m depth step",
        reached=reached_target,
        not_reached_label=f"did not reach {cfg.target_depth:g} m (no overshoot to measure)",
    )
    files["fig4"] = plot_sweep(
        sweep,
        "du_weight",
        "settling_s",
        "Np",
        out / "fig4_settling.png",
        ylabel="settling time to ±10 % [s]",
        title="Fig. 4: settling time",
        only_stable=True,
        straddle_key="overshoot_pct",
        straddle_level=100.0 * SETTLING_BAND,
        straddle_label="first overshoot crosses 10 %",
        note=(
            "Settling time = entering and staying within ±10 % of the step. A curve jumps where "
            "one more peak of the oscillation leaves that band;\n◇ marks a jump where the first "
            "overshoot itself crosses 10 % (the first peak moves into or out of the band)."
        ),
    )
    files["fig5"] = plot_sweep(
        sweep,
        "du_weight",
        "final_pitch_deg",
        "Np",
        out / "fig5_final_pitch.png",
        ylabel="final pitch at the end of the test [deg]",
        title="Fig. 5: final pitch",
        only_stable=True,
        reference=(0.0, "pitch set-point (0°)"),
    )
    return files


def reached_target(row: dict[str, Any]) -> bool:
    """Whether a run ever reached its target: it overshot it or settled in the ±10 % band.

    A run with 0 % overshoot that never settled stayed short of the target the whole time (e.g.
    a slow, unstable Np = 25 run that barely leaves the surface): its 0 % is not an overshoot.
    """
    return row["overshoot_pct"] > 0 or row["settling_s"] is not None


def format_table(rows: list[dict[str, Any]]) -> str:
    """A fixed-width text table of the main columns."""
    cols = (
        "preset",
        "states",
        "Np",
        "du_weight",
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


@dataclass(frozen=True)
class ClaimCheck:
    """One claim of the paper, what this run measured, and the verdict.

    ``verdict`` is ``"holds"``, ``"partly"`` or ``"does not hold"``.
    """

    claim: str
    measured: str
    verdict: str


def _fmt_r(values: list[float]) -> str:
    return "{" + ", ".join(f"{v:.3g}" for v in values) + "}"


def _by_np(paper: list[dict[str, Any]]) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = {}
    for row in sorted(paper, key=lambda r: (r["Np"], r["du_weight"])):
        out.setdefault(row["Np"], []).append(row)
    return out


def check_claims(
    rows: list[dict[str, Any]], fig2: tuple[int, float] = StudyConfig.fig2
) -> list[ClaimCheck]:
    """Check the seed paper's claims on the rows of a study (computed, nothing hard-coded).

    Claims about a horizon that the rows do not contain are skipped. Thresholds:
    :data:`WIDE_BAND_FRACTION` (a "wide" band), 10 % (the paper's overshoot bound),
    :data:`PITCH_CONVERGED_DEG` (a pitch that converged to 0°).
    """
    paper = [r for r in rows if r["preset"] == "paper"]
    by_np = _by_np(paper)
    checks: list[ClaimCheck] = []

    def stable(n: int) -> list[dict[str, Any]]:
        return [r for r in by_np.get(n, []) if r["stable"]]

    if 25 in by_np:
        sel, st = by_np[25], stable(25)
        short = [r for r in sel if not r["stable"] and not reached_target(r)]
        passed = [r["overshoot_pct"] for r in sel if not r["stable"] and reached_target(r)]
        text = f"stable {len(st)}/{len(sel)}"
        if passed:
            text += f"; the others overshoot {min(passed):.0f}–{max(passed):.0f} %"
        if short:
            finals = ", ".join(f"{r['final_depth_m']:.2f}" for r in short)
            text += f"; {len(short)} never reach the target (final depth {finals} m)"
        checks.append(
            ClaimCheck(
                "Np = 25: no R̄ gives a stable controller",
                text,
                "holds" if not st else "does not hold",
            )
        )
    if 50 in by_np:
        sel, st = by_np[50], stable(50)
        longer = [n for n in by_np if n > 50]
        narrower = all(len(st) < len(stable(n)) for n in longer)
        band = 0 < len(st) < len(sel)
        text = f"stable {len(st)}/{len(sel)}, du_weight ∈ {_fmt_r([r['du_weight'] for r in st])}"
        if longer:
            text += "; longer Np: " + ", ".join(f"{len(stable(n))}/{len(by_np[n])}" for n in longer)
        verdict = "holds" if band and narrower else "partly" if band else "does not hold"
        checks.append(ClaimCheck("Np = 50 is stable only in a narrow R̄ band", text, verdict))
    wide = [n for n in (75, 100) if n in by_np]
    if wide:
        ok = [len(stable(n)) >= WIDE_BAND_FRACTION * len(by_np[n]) for n in wide]
        parts = []
        for n in wide:
            st = stable(n)
            top = f", du_weight ≤ {max(r['du_weight'] for r in st):.3g}" if st else ""
            parts.append(f"Np = {n}: {len(st)}/{len(by_np[n])}{top}")
        verdict = "holds" if all(ok) else "partly" if any(ok) else "does not hold"
        checks.append(
            ClaimCheck(
                "Np = " + " and ".join(map(str, wide)) + " are stable over a wide R̄ band",
                "; ".join(parts),
                verdict,
            )
        )
    all_stable = [r for r in paper if r["stable"]]
    if all_stable:
        below = [r for r in all_stable if r["overshoot_pct"] < 10.0]
        parts = []
        for n, sel in by_np.items():
            ov = [r["overshoot_pct"] for r in sel if r["stable"]]
            if ov:
                parts.append(f"Np = {n}: {min(ov):.1f}–{max(ov):.1f} %")
        onboard = [r for r in rows if r["preset"] == "onboard"]
        text = "; ".join(parts) + f"; {len(below)}/{len(all_stable)} below 10 %"
        if onboard:
            text += f"; onboard preset {onboard[0]['overshoot_pct']:.1f} %"
        frac = len(below) / len(all_stable)
        verdict = "holds" if frac == 1 else "partly" if frac >= 0.5 else "does not hold"
        checks.append(ClaimCheck("stable runs overshoot ≈ 5 % (below 10 %)", text, verdict))
    weights = sorted({r["du_weight"] for r in paper})
    good, bad = [], []
    for w in weights:
        pts = [(r["Np"], r["settling_s"]) for r in paper if r["du_weight"] == w and r["stable"]]
        pts = [(n, s_) for n, s_ in sorted(pts) if s_ is not None]
        if len(pts) < 2:
            continue
        times = [s_ for _, s_ in pts]
        (good if all(a <= b for a, b in itertools.pairwise(times)) else bad).append(w)
    if good or bad:
        text = f"settling grows with Np at du_weight ∈ {_fmt_r(good)}" if good else "at no R̄"
        if bad:
            text += f"; not at du_weight ∈ {_fmt_r(bad)}"
        verdict = "holds" if not bad else "partly" if good else "does not hold"
        checks.append(ClaimCheck("shorter Np settles faster", text, verdict))
    if all_stable:
        pitches = [abs(r["final_pitch_deg"]) for r in all_stable]
        conv = sum(p <= PITCH_CONVERGED_DEG for p in pitches)
        text = (
            f"{conv}/{len(pitches)} stable runs end within ±{PITCH_CONVERGED_DEG:g}° "
            f"(largest |final pitch| {max(pitches):.2f}°)"
        )
        verdict = "holds" if conv == 0 else "does not hold" if conv > len(pitches) / 2 else "partly"
        checks.append(ClaimCheck("the pitch never converges to 0°", text, verdict))
        medians = {
            n: float(np.median([abs(r["final_pitch_deg"]) for r in sel if r["stable"]]))
            for n, sel in by_np.items()
            if any(r["stable"] for r in sel)
        }
        if len(medians) >= 2:
            vals = list(medians.values())
            mono = all(a <= b for a, b in itertools.pairwise(vals))
            checks.append(
                ClaimCheck(
                    "lower Np converges better towards 0° pitch",
                    "median |final pitch| "
                    + ", ".join(f"Np = {n}: {v:.3f}°" for n, v in medians.items()),
                    "holds" if mono else "does not hold",
                )
            )
    case = [r for r in paper if r["Np"] == fig2[0] and r["du_weight"] == fig2[1]]
    if case:
        c = case[0]
        true_os, meas_os = c["overshoot_pct"], c["overshoot_measured_pct"]
        much = meas_os - true_os >= 0.5 * meas_os
        verdict = "holds" if much else "partly" if meas_os > true_os else "does not hold"
        checks.append(
            ClaimCheck(
                "the measured overshoot (7.6 % in Fig. 2) is inflated by sensor noise; the real "
                "one is much less",
                f"Np = {fig2[0]}, R̄ = {fig2[1]:g}: {true_os:.1f} % on the true depth, "
                f"{meas_os:.1f} % on the noisy measurement (noise adds "
                f"{meas_os - true_os:+.1f} points)",
                verdict,
            )
        )
    return checks


def horizon_summary(rows: list[dict[str, Any]]) -> list[str]:
    """One line per horizon of the paper preset: stable runs, their band, overshoot, settling."""
    paper = [r for r in rows if r["preset"] == "paper"]
    lines = []
    for n, sel in _by_np(paper).items():
        stable = [r for r in sel if r["stable"]]
        lo, hi = (stable[0]["du_weight"], stable[-1]["du_weight"]) if stable else (0, 0)
        band = f"du_weight ∈ [{lo:g}, {hi:g}]" if stable else "none"
        text = f"  Np = {n:3d}: stable {len(stable)}/{len(sel)} ({band})"
        if stable:
            ov = [r["overshoot_pct"] for r in stable]
            text += f", overshoot {min(ov):.1f}–{max(ov):.1f} %"
            st = [r["settling_s"] for r in stable if r["settling_s"] is not None]
            if st:
                text += f", settling {min(st):.1f}–{max(st):.1f} s"
            pitch = max(abs(r["final_pitch_deg"]) for r in stable)
            text += f", |final pitch| ≤ {pitch:.2f}°"
        lines.append(text)
    return lines


def claims_summary(rows: list[dict[str, Any]], fig2: tuple[int, float] = StudyConfig.fig2) -> str:
    """The run per horizon, then each paper claim with its verdict and measured numbers.

    The verdicts come from :func:`check_claims` on ``rows`` (nothing is hard-coded).
    """
    lines = ["this run, per horizon:", *horizon_summary(rows), ""]
    lines.append("paper claims against this run (verdicts computed from the rows above):")
    for c in check_claims(rows, fig2):
        lines.append(f"  [{c.verdict}] {c.claim}")
        lines.append(f"      measured: {c.measured}")
    return "\n".join(lines)
