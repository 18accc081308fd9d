"""Cross-validate every QP backend on the 60 MPC test QPs; write a table, CSV, JSON and a plot."""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from mpc_casadi.crossval import default_specs, run_crossval, write_csv, write_json
from mpc_casadi.testsets import load_testset


def plot_times(result, path: Path) -> None:
    labels = [s.backend for s in result.summaries]
    data = [
        [r.solve_time * 1e3 for r in result.rows if r.backend == label] for label in labels
    ]
    fig, ax = plt.subplots(figsize=(10, 0.38 * len(labels) + 1.5))
    ax.boxplot(data, orientation="horizontal", tick_labels=labels, showfliers=True)
    ax.set_xscale("log")
    ax.set_xlabel("wall-clock solve time per QP [ms] (median of cold repeats, log scale)")
    ax.set_title("60 MPC QPs (LIPMWALK n=16, WHLIPBAL n=50): solve time per backend")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def hildreth_report(result) -> str:
    """Where Hildreth's stopping rule stops before the point is accurate."""
    lines = []
    for label in ("hildreth[paper]", "hildreth"):
        rows = [r for r in result.rows if r.backend == label]
        if not rows:
            continue
        early = [r for r in rows if r.status != "max_iter" and not r.success[1e-6]]
        capped = [r for r in rows if r.status == "max_iter"]
        zero = [r for r in rows if r.iterations == 0]
        lines.append(
            f"{label}: {len(zero)} QPs with 0 sweeps (unconstrained optimum feasible), "
            f"{len(capped)} hit the sweep cap, {len(early)} stopped by Σ(Δλ)² < tol "
            f"without 1e-6 accuracy"
            + (f" (worst primal residual {max(r.primal_residual for r in early):.1e})"
               if early else "")
        )
        for fam in ("LIPMWALK", "WHLIPBAL"):
            fr = [r for r in rows if r.problem.startswith(fam)]
            lines.append(
                f"  {fam}: ok@1e-6 {sum(r.success[1e-6] for r in fr)}/{len(fr)}, "
                f"median sweeps {np.median([r.iterations for r in fr]):.0f}, "
                f"max primal residual {max(r.primal_residual for r in fr):.1e}"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--repeats", type=int, default=10, help="cold solves per QP and backend")
    ap.add_argument("--backends", nargs="*", help="registry names (default: all + hildreth[paper])")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    problems = load_testset()
    specs = default_specs() if not args.backends else args.backends
    result = run_crossval(problems, specs, repeats=args.repeats)
    table = result.table()
    header = (
        f"{len(problems)} QPs, reference {result.reference}, agree = ‖x−x_ref‖∞/(1+‖x_ref‖∞) ≤ "
        f"{result.agree_tol:g}, {args.repeats} cold repeats, Python {platform.python_version()}"
    )
    report = f"{header}\n{table}\n\n{hildreth_report(result)}\n"
    print(report)
    (args.out / "summary.txt").write_text(report)
    write_csv(result.rows, args.out / "rows.csv")
    write_json(result, args.out / "results.json")
    plot_times(result, args.out / "solve_times.png")
    print(f"wrote {args.out}/summary.txt, rows.csv, results.json, solve_times.png", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
