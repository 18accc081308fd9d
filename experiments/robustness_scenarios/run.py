"""Closed-loop robustness of the onboard Delphin2 depth/pitch MPC on the nonlinear plant.

Every scenario starts at rest on the surface, steps the depth demand to 1 m at t = 0 (pitch
demand 0) and runs ``--duration`` seconds at 10 Hz on the nonlinear 6-state plant with thruster
lag and noisy sensors (``tank_simulator``). A fault is applied either from the start (mass,
thruster lag) or at ``t_event`` (buoyancy, dropouts, spikes). Reported per scenario: step
overshoot and settling time (the paper's definitions, 10 % band), the worst depth excursion
after the event, the recovery time (back inside ±5 cm for good), the steady offset (mean depth
error over the last 30 s), the minimum depth after the event, the maximum depth reached, the
maximum |pitch| and the number of samples with an input outside its amplitude or rate limits.
Writes ``results/table.csv``,
``results/results.json``, ``results/summary.txt`` and ``results/depth.png``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpc_casadi.delphin2 import Delphin2Parameters, delphin2_model, hover_trim
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller, tank_simulator
from mpc_casadi.sim.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.sim.metrics import step_metrics

DT = 0.1
TARGET = 1.0
BAND = 0.05  # m, recovery band after an event
P0 = Delphin2Parameters()
TUNINGS = {"onboard": ONBOARD, "paper": PAPER_FIG2}


@dataclass
class Scenario:
    """One robustness case: plant parameters from the start, events, a measurement filter."""

    name: str
    description: str
    params: Delphin2Parameters = P0
    event_model: Delphin2Parameters | None = None
    measurement_filter: Callable[[int, np.ndarray], np.ndarray] | None = None
    start_depth: float | None = None
    tags: list[str] = field(default_factory=list)


def _window_filter(k0: int, n: int, change: Callable[[np.ndarray], np.ndarray]):
    def filt(k: int, y: np.ndarray) -> np.ndarray:
        return change(y.copy()) if k0 <= k < k0 + n else y

    return filt


def _spike(amount: float) -> Callable[[np.ndarray], np.ndarray]:
    def change(y: np.ndarray) -> np.ndarray:
        y[0] += amount
        return y

    return change


def _nan(y: np.ndarray) -> np.ndarray:
    return np.full_like(y, np.nan)


def scenarios(t_event: float) -> list[Scenario]:
    """The scenario list; events at ``t_event`` seconds."""
    k0 = round(t_event / DT)
    B0 = P0.B
    return [
        Scenario("nominal", "nominal plant"),
        Scenario(
            "buoyancy_lost_50",
            f"net buoyancy 5 N → 2.5 N up at t={t_event:g} s",
            event_model=P0.with_changes(B=0.5 * B0),
        ),
        Scenario(
            "buoyancy_gained_50",
            f"net buoyancy 5 N → 7.5 N up at t={t_event:g} s",
            event_model=P0.with_changes(B=1.5 * B0),
        ),
        Scenario("mass_plus_20", "heave mass M +20 % (plant only)", P0.with_changes(M=1.2 * P0.M)),
        Scenario("mass_minus_20", "heave mass M −20 % (plant only)", P0.with_changes(M=0.8 * P0.M)),
        Scenario(
            "thruster_lag_x2",
            "thruster time constant 0.43 s → 0.86 s",
            P0.with_changes(T_T=2 * P0.T_T),
        ),
        Scenario(
            "dropout_1s",
            f"both outputs NaN for 1 s from t={t_event:g} s",
            measurement_filter=_window_filter(k0, 10, _nan),
        ),
        Scenario(
            "dropout_5s",
            f"both outputs NaN for 5 s from t={t_event:g} s",
            measurement_filter=_window_filter(k0, 50, _nan),
        ),
        Scenario(
            "spike_down_2m",
            "one depth sample +2 m (reads deeper)",
            measurement_filter=_window_filter(k0, 1, _spike(2.0)),
        ),
        Scenario(
            "spike_up_2m",
            "one depth sample −2 m (reads shallower)",
            measurement_filter=_window_filter(k0, 1, _spike(-2.0)),
        ),
        Scenario(
            "spike_burst_up_2m",
            "depth −2 m for 0.5 s (5 samples)",
            measurement_filter=_window_filter(k0, 5, _spike(-2.0)),
        ),
        Scenario(
            "gross_spike_up_1000m",
            "one depth sample −1000 m (a corrupted word; finite so not rejected)",
            measurement_filter=_window_filter(k0, 1, _spike(-1000.0)),
            tags=["regression: was a library bug"],
        ),
        Scenario(
            "buoyancy_lost_50_and_dropout",
            f"buoyancy 5 → 2.5 N at t={t_event:g} s and 1 s NaN dropout 2 s later",
            event_model=P0.with_changes(B=0.5 * B0),
            measurement_filter=_window_filter(k0 + 20, 10, _nan),
        ),
        Scenario(
            "restart_at_2m_dropout_1s",
            "controller (re)started hovering at 2 m, first 1 s of measurements NaN, r = 2 m",
            measurement_filter=_window_filter(0, 10, _nan),
            start_depth=2.0,
            tags=["regression: was a library bug"],
        ),
        Scenario(
            "buoyancy_lost_80",
            f"net buoyancy 5 N → 1 N up at t={t_event:g} s: below the 2×0.7 N thrust floor",
            event_model=P0.with_changes(B=0.2 * B0),
            tags=["outside-envelope"],
        ),
    ]


def run_scenario(sc: Scenario, tuning, duration: float, t_event: float, seed: int) -> dict:
    """Run one scenario; return its metrics and the time series."""
    steps = round(duration / DT)
    target = TARGET if sc.start_depth is None else sc.start_depth
    if sc.start_depth is None:
        ctrl = delphin2_controller(tuning)
        sim = tank_simulator(sc.params, seed=seed)
    else:
        _, u_trim = hover_trim(sc.params, thruster_lag=True)
        ctrl = delphin2_controller(tuning, u0=u_trim)
        sim = tank_simulator(sc.params, seed=seed, u0=u_trim)
        sim.reset(np.r_[sc.start_depth, 0.0, 0.0, 0.0, u_trim])
    events = []
    if sc.event_model is not None:
        model = delphin2_model(sc.event_model, thruster_lag=True)
        events.append((t_event, lambda s, m=model: s.replace_model(m)))
    res: ClosedLoopResult = run_closed_loop(
        ctrl,
        sim,
        [target, 0.0],
        steps,
        events=events,
        measurement_filter=sc.measurement_filter,
    )
    z, theta, t = res.y_true[:, 0], res.y_true[:, 1], res.t
    k_ev = round(t_event / DT)
    err = z - target
    out = {"name": sc.name, "description": sc.description, "tags": ",".join(sc.tags)}
    if sc.start_depth is None:
        m = step_metrics(t[:k_ev], z[:k_ev], 0.0, TARGET)
        out["overshoot_pct"] = m.overshoot_pct
        out["settling_time_s"] = m.settling_time
    else:
        out["overshoot_pct"] = float("nan")
        out["settling_time_s"] = float("nan")
    after = slice(k_ev if sc.start_depth is None else 0, None)
    e_after = err[after]
    out["max_excursion_after_event_m"] = float(e_after[np.argmax(np.abs(e_after))])
    outside = np.flatnonzero(np.abs(e_after) > BAND)
    if outside.size == 0:
        out["recovery_time_s"] = 0.0
    elif outside[-1] == e_after.size - 1:
        out["recovery_time_s"] = float("nan")
    else:
        out["recovery_time_s"] = float((outside[-1] + 1) * DT)
    tail = t >= t[-1] - 30.0
    out["steady_offset_m"] = float(np.mean(err[tail]))
    out["final_error_m"] = float(np.mean(err[-20:]))
    out["min_depth_after_event_m"] = float(np.min(z[after]))
    out["max_depth_m"] = float(np.max(z))
    out["max_abs_pitch_deg"] = float(np.rad2deg(np.max(np.abs(theta))))
    out["limit_violations"] = res.limit_violations()
    out["steps"] = steps
    out["src_qp"] = res.sources.count("qp")
    out["src_shifted_plan"] = res.sources.count("shifted_plan")
    out["src_hold"] = res.sources.count("hold")
    out["invalid_measurements"] = ctrl.counters.invalid_measurement
    out["series"] = {"t": t, "z": z, "theta": theta, "u": res.u}
    return out


COLUMNS = [
    "name",
    "overshoot_pct",
    "settling_time_s",
    "max_excursion_after_event_m",
    "recovery_time_s",
    "steady_offset_m",
    "min_depth_after_event_m",
    "max_depth_m",
    "max_abs_pitch_deg",
    "limit_violations",
    "src_qp",
    "src_shifted_plan",
    "src_hold",
    "invalid_measurements",
    "tags",
]


def fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if not np.isfinite(v) else f"{v:.3f}"
    return str(v)


def markdown_table(rows: list[dict]) -> str:
    head = "| " + " | ".join(COLUMNS) + " |"
    sep = "|" + "---|" * len(COLUMNS)
    body = ["| " + " | ".join(fmt(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def plot(rows: list[dict], path: Path, t_event: float) -> None:
    n = len(rows)
    cols = 3
    nrows = (n + cols - 1) // cols
    fig, axes = plt.subplots(nrows, cols, figsize=(15, 2.6 * nrows), sharex=True, squeeze=False)
    for ax, r in zip(axes.flat, rows, strict=False):
        s = r["series"]
        ax.plot(s["t"], s["z"], lw=1.0, label="depth Z [m]")
        ax.plot(s["t"], np.rad2deg(s["theta"]) / 10.0, lw=0.8, label="pitch θ [10°]")
        ax.axvline(t_event, color="k", lw=0.5, ls=":")
        ax.set_title(r["name"], fontsize=9)
        ax.invert_yaxis()
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7, loc="lower right")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Onboard Delphin2 MPC on the nonlinear plant (depth axis down)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run every scenario and write the table, CSV, JSON and plot."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=180.0, help="seconds per scenario")
    ap.add_argument("--t-event", type=float, default=60.0, help="fault time [s]")
    ap.add_argument("--tuning", choices=sorted(TUNINGS), default="onboard")
    ap.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    tuning = TUNINGS[args.tuning]
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for sc in scenarios(args.t_event):
        rows.append(run_scenario(sc, tuning, args.duration, args.t_event, args.seed))
        print(f"  {sc.name}: done", file=sys.stderr)
    table = markdown_table(rows)
    header = (
        f"tuning={args.tuning} ({dataclasses.asdict(tuning)}), duration={args.duration:g} s, "
        f"t_event={args.t_event:g} s, seed={args.seed}"
    )
    print(header)
    print(table)
    (args.out / "summary.txt").write_text(header + "\n\n" + table + "\n")
    with open(args.out / "table.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[*COLUMNS, "description", "final_error_m", "steps"])
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in w.fieldnames})
    meta = {"tuning": args.tuning, "duration_s": args.duration, "t_event_s": args.t_event}
    json_rows = [{k: v for k, v in r.items() if k != "series"} for r in rows]
    (args.out / "results.json").write_text(json.dumps({**meta, "rows": json_rows}, indent=2))
    plot(rows, args.out / "depth.png", args.t_event)
    return 0


if __name__ == "__main__":
    sys.exit(main())
