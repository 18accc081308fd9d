"""Does a Riccati terminal cost make the paper's short horizon (Np = 25) work on the real plant?"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from mpc_casadi.delphin2.features import (
    feature_controller,
    tank_test,
    unconstrained_spectral_radius,
)
from mpc_casadi.delphin2.paper_study import DEFAULT_WEIGHTS
from mpc_casadi.delphin2.presets import PAPER_FIG2

CASES = (
    ("Np=25", 25, None),
    ("Np=25 + Riccati terminal", 25, "riccati"),
    ("Np=100", 100, None),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--quick", action="store_true", help="three weights only")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    weights = (0.4, 1.25, 12.0) if args.quick else DEFAULT_WEIGHTS
    rows = []
    jobs = [(label, Np, tw, r) for r in weights for (label, Np, tw) in CASES]
    for label, Np, tw, r in tqdm(jobs, desc="tank tests"):  # interleaved: same load for each
        tuning = dataclasses.replace(PAPER_FIG2, Np=Np, r=r)
        ctrl = feature_controller(tuning, terminal_weight=tw)
        run = tank_test(ctrl)
        rows.append(
            {
                "case": label,
                "Np": Np,
                "terminal": tw or "none",
                "r": r,
                "spectral_radius": round(unconstrained_spectral_radius(ctrl), 5),
                "overshoot_pct": round(run.overshoot_pct, 2),
                "settling_s": None if not run.stable else round(run.settling_s, 2),
                "stable": run.stable,
                "reached_target": bool(run.result.y_true[:, 0].max() >= 0.9),
                "final_pitch_deg": round(run.final_pitch_deg, 3),
                "median_step_us": round(run.median_step_us, 1),
                "max_iterations": run.max_iterations,
            }
        )
    with open(args.out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    head = ("case", "r", "|λ|max", "OS %", "settle s", "stable", "step µs")
    print(f"{head[0]:26} " + " ".join(f"{h:>8}" for h in head[1:]))
    for row in rows:
        st = "-" if row["settling_s"] is None else f"{row['settling_s']:.1f}"
        print(
            f"{row['case']:26} {row['r']:8.2f} {row['spectral_radius']:8.4f} "
            f"{row['overshoot_pct']:8.1f} {st:>8} {row['stable']!s:>8} {row['median_step_us']:8.0f}"
        )
    for label, _, _ in CASES:
        mine = [r for r in rows if r["case"] == label]
        print(
            f"{label}: stable {sum(r['stable'] for r in mine)}/{len(mine)}, "
            f"median step {np.median([r['median_step_us'] for r in mine]):.0f} µs"
        )
    t25 = np.median([r["median_step_us"] for r in rows if r["case"] == CASES[1][0]])
    t100 = np.median([r["median_step_us"] for r in rows if r["case"] == CASES[2][0]])
    print(f"step time Np=25 + terminal / Np=100 = {t25 / t100:.2f}")

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for label, _, _ in CASES:
        mine = [r for r in rows if r["case"] == label]
        rs = [r["r"] for r in mine]
        reached = [r for r in mine if r["reached_target"]]
        (line,) = axes[0].semilogx(
            [r["r"] for r in reached], [r["overshoot_pct"] for r in reached], "o-", label=label
        )
        axes[1].semilogx(rs, [r["spectral_radius"] for r in mine], "o-", label=label)
        bad = [r for r in reached if not r["stable"]]
        axes[0].semilogx([r["r"] for r in bad], [r["overshoot_pct"] for r in bad], "kx", ms=9)
        missed = [r for r in mine if not r["reached_target"]]
        axes[0].semilogx(
            [r["r"] for r in missed],
            [-8.0] * len(missed),
            "o",
            mfc="none",
            color=line.get_color(),
            ms=9,
        )
    axes[0].plot(
        [], [], "o", mfc="none", color="grey", ms=9, label="never reached 0.9 m (drawn below 0)"
    )
    axes[0].plot([], [], "kx", label="did not settle (±10 % band)")
    axes[0].axhline(5.0, color="grey", ls=":", label="paper's ≈ 5 %")
    axes[0].set(
        xlabel="input weight r (R̄ = r·I)",
        ylabel="depth overshoot [%]",
        title="Tank test 0 → 1 m, nonlinear plant",
    )
    axes[1].axhline(1.0, color="red", ls="-.", label="unit circle")
    axes[1].set(
        xlabel="input weight r (R̄ = r·I)",
        ylabel="max |pole| (unconstrained, linear)",
        title="Unconstrained closed-loop spectral radius",
    )
    for ax in axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "terminal_cost.png", dpi=120)
    print(f"wrote {args.out / 'results.csv'}, {args.out / 'terminal_cost.png'}")


if __name__ == "__main__":
    main()
