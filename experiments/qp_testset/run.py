"""Cross-validate every QP backend on the 60 MPC test QPs (table, CSV, JSON, plot), or with
``--maros-meszaros`` judge every backend's statuses on the 45 shipped Maros–Meszaros QPs."""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from mpc_casadi.core.errors import MpcCasadiError
from mpc_casadi.core.quiet import c_stdout_silenced
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.crossval import default_specs, run_crossval, write_csv, write_json
from mpc_casadi.qp.solvers import available_backends, make_backend
from mpc_casadi.qp.testsets import load_maros_meszaros, load_testset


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


def mm_outcome(ref, sol) -> str:
    """Classify one answer on a (feasible, published-optimum) Maros–Meszaros QP."""
    p = ref.problem
    if sol.status is SolverStatus.SOLVED:
        f = p.objective(sol.x) + ref.offset
        viol = p.residuals(sol.x).primal
        wrong = abs(f - ref.optimum) > 1e-4 * max(1.0, abs(ref.optimum)) or viol > 1e-5 * max(
            1.0, sol.residuals.primal_scale
        )
        return "WRONG_SOLVED" if wrong else "solved"
    if sol.status in (SolverStatus.PRIMAL_INFEASIBLE, SolverStatus.DUAL_INFEASIBLE):
        return "FALSE_INFEASIBLE"
    if "unverified_claim" in sol.info:
        return "unverified_claim"
    return sol.status.value


def run_maros_meszaros(out: Path, backends: list[str] | None, time_limit: float) -> str:
    """Every backend on every shipped Maros–Meszaros QP: counts per outcome, rows as CSV."""
    problems = load_maros_meszaros()
    names = backends or available_backends()
    rows = []
    with c_stdout_silenced():
        for name in tqdm(names, desc="backends"):
            for pname, ref in problems.items():
                t0 = time.perf_counter()
                try:
                    b = make_backend(name, ref.problem)
                    b.set_time_limit(time_limit)
                    sol = b.solve()
                    outcome, status, native = (
                        mm_outcome(ref, sol), sol.status.value, sol.native_status
                    )
                except MpcCasadiError as exc:  # typed setup failure
                    outcome, status, native = "setup_error", "error", f"{type(exc).__name__}: {exc}"
                rows.append((name, pname, outcome, status, native.replace(",", ";")[:120],
                             time.perf_counter() - t0))
    with open(out / "maros_meszaros_rows.csv", "w") as f:
        f.write("backend,problem,outcome,status,native_status,seconds\n")
        for r in rows:
            f.write(",".join(str(v) for v in r[:-1]) + f",{r[-1]:.4f}\n")
    cols = ["solved", "solved_inaccurate", "WRONG_SOLVED", "FALSE_INFEASIBLE", "unverified_claim",
            "max_iter", "time_limit", "nonconvex", "invalid_input", "other"]
    lines = [f"{len(problems)} Maros–Meszaros QPs (n ≤ 300), per-solve time limit {time_limit} s "
             "where the backend has one; wrong = |f − f*| > 1e-4·max(1, |f*|) or violation > "
             "1e-5·max(1, scale)",
             "| backend | " + " | ".join(cols) + " | total s |",
             "|---" * (len(cols) + 2) + "|"]
    for name in names:
        mine = [r for r in rows if r[0] == name]
        counts = {c: 0 for c in cols}
        for r in mine:
            counts[r[2] if r[2] in counts else "other"] += 1
        total = sum(r[5] for r in mine)
        cells = " | ".join(str(counts[c]) for c in cols)
        lines.append(f"| {name} | {cells} | {total:.1f} |")
    wrong = sum(r[2] == "WRONG_SOLVED" for r in rows)
    false_inf = sum(r[2] == "FALSE_INFEASIBLE" for r in rows)
    lines.append(f"\ntotal wrong-but-solved: {wrong}; total false infeasible: {false_inf}")
    report = "\n".join(lines)
    (out / "maros_meszaros_summary.txt").write_text(report + "\n")
    return report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--repeats", type=int, default=10, help="cold solves per QP and backend")
    ap.add_argument("--backends", nargs="*", help="registry names (default: all + hildreth[paper])")
    ap.add_argument("--maros-meszaros", action="store_true",
                    help="run the Maros–Meszaros status study instead of the MPC cross-validation")
    ap.add_argument("--time-limit", type=float, default=10.0,
                    help="per-solve limit (s) of the Maros–Meszaros study, where supported")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.maros_meszaros:
        print(run_maros_meszaros(args.out, args.backends, args.time_limit))
        return 0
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
