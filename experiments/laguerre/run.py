"""Laguerre functions (Wang 2009, ch. 3) against the onboard Nc = 8 moves on the Delphin2 tank test.

Per controller: the response on the nonlinear plant (overshoot, settling), the QP size, Hildreth
sweeps, the Python step (median of time.perf_counter around make_step over the run), the generated
C step (harness_bench.c, CLOCK_MONOTONIC around 600 steps, best of the repeats, gcc -O2, double)
and the generated data size (bytes of <prefix>_data.c compiled with gcc -O2, `size`).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from mpc_casadi.codegen import build_executable, generate, write_trace_file
from mpc_casadi.delphin2.c_trace import record
from mpc_casadi.delphin2.features import feature_controller, tank_test
from mpc_casadi.delphin2.presets import ONBOARD


def c_step_time(ctrl, work: Path, tag: str, repeat: int) -> tuple[float, int]:
    """Best per-step time of the generated C step on a 600-step recorded trace, and data bytes."""
    tr = record(ctrl, 600)
    res = generate(ctrl, work / f"b_{tag}", precision="double")
    exe = build_executable(res, "harness_bench.c", work / f"bench_{tag}")
    trace = write_trace_file(work / f"trace_{tag}.txt", tr.y, tr.r)
    with trace.open() as fh:
        out = subprocess.run(
            [str(exe), str(repeat)], stdin=fh, capture_output=True, text=True, check=True
        ).stdout.split()
    data_c = next(p for p in res.files if p.name.endswith("_data.c"))
    obj = work / f"data_{tag}.o"
    subprocess.run(
        ["gcc", "-O2", "-c", str(data_c), "-I", str(data_c.parent), "-o", str(obj)], check=True
    )
    size = subprocess.run(["size", str(obj)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in size.stdout.splitlines()[1].split()[:3])
    return float(out[out.index("best_ns") + 1]) * 1e-9, text + data + bss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--repeat", type=int, default=20, help="C benchmark passes")
    ap.add_argument("--quick", action="store_true", help="two Laguerre cases only")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    cases: list[tuple[str, dict]] = [("Nc=8 (onboard)", {})]
    Ns = (3, 6) if args.quick else (3, 4, 5, 6)
    cases += [(f"Laguerre a=0.5 N={n} over 8 moves", {"laguerre": (0.5, n)}) for n in Ns]
    cases += [(f"Laguerre a=0.8 N={n} over 40 moves", {"Nc": 40, "laguerre": (0.8, n)}) for n in Ns]
    rows, runs = [], {}
    with tempfile.TemporaryDirectory() as d:
        for i, (label, change) in enumerate(tqdm(cases, desc="controllers")):
            ctrl = feature_controller(ONBOARD, **change)
            run = tank_test(ctrl)
            t_c, data_bytes = c_step_time(
                feature_controller(ONBOARD, **change), Path(d), str(i), args.repeat
            )
            runs[label] = run
            rows.append(
                {
                    "controller": label,
                    "qp_variables": ctrl.formulation.n_var,
                    "qp_rows": ctrl.formulation.constraints.M.shape[0],
                    "overshoot_pct": round(run.overshoot_pct, 2),
                    "settling_s": None if not run.stable else round(run.settling_s, 2),
                    "max_sweeps": run.max_iterations,
                    "mean_sweeps": round(float(np.mean(run.result.iterations)), 2),
                    "python_step_us": round(run.median_step_us, 1),
                    "c_step_us": round(t_c * 1e6, 3),
                    "c_data_bytes": data_bytes,
                    "thrust_activity_N": round(run.thrust_activity, 2),
                }
            )
    with open(args.out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (args.out / "results.json").write_text(json.dumps(rows, indent=1))
    keys = list(rows[0])
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(str(row[k]) for k in keys))
    fig, axes = plt.subplots(2, 1, figsize=(9, 6.5), sharex=True)
    for label, run in runs.items():
        res = run.result
        axes[0].plot(res.t, res.y_true[:, 0], label=label)
        axes[1].plot(res.t, res.u[:, 0], label=label)
    axes[0].axhline(1.0, color="k", ls="--", lw=0.8, label="set-point 1 m")
    axes[0].axhspan(0.9, 1.1, color="grey", alpha=0.15, label="±10 % band")
    axes[0].set(
        ylabel="depth [m] (down +)", title="Onboard tuning, nonlinear plant: Laguerre vs Nc = 8"
    )
    axes[0].invert_yaxis()
    for lim in (0.7, 10.0):
        axes[1].axhline(lim, color="red", ls="-.", lw=0.8)
    axes[1].plot([], [], color="red", ls="-.", lw=0.8, label="thrust limits 0.7 / 10 N")
    axes[1].set(xlabel="time [s]", ylabel="front thrust T0 [N]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(args.out / "laguerre.png", dpi=120)
    print(f"wrote {args.out / 'results.csv'}, {args.out / 'laguerre.png'}")


if __name__ == "__main__":
    main()
