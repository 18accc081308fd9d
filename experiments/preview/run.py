"""A survey depth pattern with and without reference preview (Delphin2, nonlinear plant)."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpc_casadi.delphin2.features import (
    constant_of,
    feature_controller,
    preview_of,
    survey_profile,
    tank_test,
)
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2

DURATION = 120.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows, runs = [], {}
    for tname, tuning in (
        ("Fig. 2 (Np=50, R̄=1.25)", PAPER_FIG2),
        ("onboard (Np=100, R̄=12)", ONBOARD),
    ):
        for mode in ("constant set-point", "preview"):
            ctrl = feature_controller(tuning)
            r = (
                constant_of(survey_profile)
                if mode == "constant set-point"
                else preview_of(survey_profile, tuning.Np)
            )
            run = tank_test(ctrl, DURATION, target=1.0, setpoint=r)
            res = run.result
            ref = np.array([survey_profile(t) for t in res.t])
            err = res.y_true[:, 0] - ref
            rows.append(
                {
                    "tuning": tname,
                    "mode": mode,
                    "rms_depth_error_m": round(float(np.sqrt(np.mean(err**2))), 4),
                    "max_abs_depth_error_m": round(float(np.max(np.abs(err))), 4),
                    "thrust_activity_N": round(run.thrust_activity, 2),
                    "max_abs_pitch_deg": round(
                        float(np.rad2deg(np.abs(res.y_true[:, 1]).max())), 2
                    ),
                    "limit_violations": res.limit_violations(),
                    "median_step_us": round(run.median_step_us, 1),
                }
            )
            runs[(tname, mode)] = (res, ref)
    with open(args.out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    keys = list(rows[0])
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(str(row[k]) for k in keys))
    fig, axes = plt.subplots(2, 2, figsize=(12, 6.5), sharex=True)
    for col, tname in enumerate(dict.fromkeys(k[0] for k in runs)):
        for mode, style in (("constant set-point", "-"), ("preview", "-")):
            res, ref = runs[(tname, mode)]
            axes[0, col].plot(res.t, res.y_true[:, 0], style, label=mode)
            axes[1, col].plot(res.t, res.u[:, 0], style, label=f"T0, {mode}")
        axes[0, col].plot(res.t, ref, "k--", lw=0.9, label="survey depth set-point")
        axes[0, col].invert_yaxis()
        axes[0, col].set(title=tname, ylabel="depth [m] (down +)")
        for lim in (0.7, 10.0):
            axes[1, col].axhline(lim, color="red", ls="-.", lw=0.8)
        axes[1, col].plot([], [], color="red", ls="-.", lw=0.8, label="thrust limits")
        axes[1, col].set(xlabel="time [s]", ylabel="front thrust T0 [N]")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "preview.png", dpi=120)
    print(f"wrote {args.out / 'results.csv'}, {args.out / 'preview.png'}")


if __name__ == "__main__":
    main()
