"""Generated C step vs the same step with DAQP's C solver, on the host (one run, ratios).

Both executables are the generated controller bundle (observer, q/h update, QP, residual check,
fallback ladder, clamp) compiled with ``gcc -O2``; the peer replaces the bundle's ``hildreth.c``
by ``hildreth_daqp.c`` (DAQP 0.11.0's C solver, set up once, q/h updated in place, its working
set kept as warm start). DAQP's C sources come from its source distribution, downloaded at
build time into a temporary folder (``pip download --no-binary daqp daqp==0.11.0``; never
stored in the repository). ``bench_steps.c`` replays a recorded closed loop ``--inner`` times
and reports each step's best time (``clock_gettime`` inside C); the executables run in
alternation ``--rounds`` times and a step's time is the median over the rounds. Steps are
"active" when the Python reference (Hildreth, accurate) needed sweeps, "quiet" otherwise.
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
import tarfile
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mpc_casadi.codegen import generate, write_trace_file
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller, tank_simulator
from mpc_casadi.delphin2.scenarios import AGGRESSIVE, constrained_dive
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.sim.closed_loop import run_closed_loop

HERE = Path(__file__).parent
DAQP_VERSION = "0.11.0"
CFLAGS = ("-std=c99", "-O2")
HILDRETH_LABELS = ("C hildreth (accurate)", "C hildreth (paper)", "C hildreth (fast)")


def fetch_daqp(tmp: Path) -> Path:
    """DAQP's ``csrc`` from its sdist, downloaded with pip into ``tmp``."""
    subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", "daqp",
                    f"daqp=={DAQP_VERSION}", "-d", str(tmp), "-q"], check=True)
    sdist = next(tmp.glob(f"daqp-{DAQP_VERSION}.tar.gz"))
    with tarfile.open(sdist) as tar:
        tar.extractall(tmp, filter="data")
    return tmp / f"daqp-{DAQP_VERSION}" / "csrc"


def cases():
    """(name, tuning) of the benchmarked controllers; the dives use the constrained-dive trace."""
    return [
        ("onboard (Nc=8, first move limited)", ONBOARD, "step"),
        ("PAPER_FIG2 (Nc=8, first move limited)", PAPER_FIG2, "step"),
        ("dive, all-move limits, Nc=8 (64 rows)", AGGRESSIVE, "dive"),
        ("dive, all-move limits, Nc=32 (256 rows)", replace(AGGRESSIVE, Nc=32), "dive"),
    ]


def controller(tuning, settings):
    return delphin2_controller(tuning, backend_settings=settings, fallback=FallbackSettings())


def record(tuning, kind, steps):
    """Measurements, set-points and active-step mask of the Python reference (accurate)."""
    ctrl = controller(tuning, HildrethSettings())
    if kind == "dive":
        sc = constrained_dive(tuning=tuning, duration=steps * 0.1)
        run = run_closed_loop(ctrl, sc.make_simulator(), sc.setpoint, sc.steps, events=sc.events)
    else:
        run = run_closed_loop(ctrl, tank_simulator(seed=0, u0=ctrl.u), [1.0, 0.0], steps)
    return run.y_meas, run.r, run.iterations > 0


def build(result, out: Path, peer: Path | None = None, vendor=(), includes=()) -> Path:
    """Compile bundle + bench harness into one executable; ``peer`` replaces ``hildreth.c``."""
    own = [s for s in result.sources if not (peer is not None and s.name == "hildreth.c")]
    own.append(HERE / "bench_steps.c")
    incs = [f"-I{d}" for d in (*result.include_dirs, *includes)]
    objs = []
    for src, flags in [(s, CFLAGS) for s in own] + [(s, ("-O2", "-w")) for s in
                                                      ([peer] if peer else []) + list(vendor)]:
        obj = out.parent / f"{out.name}__{src.stem}.o"
        subprocess.run(["gcc", *flags, *incs, "-c", str(src), "-o", str(obj)], check=True)
        objs.append(str(obj))
    subprocess.run(["gcc", *objs, "-lm", "-o", str(out)], check=True)
    return out


def run_exe(exe: Path, trace: Path, inner: int) -> tuple[np.ndarray, np.ndarray]:
    with trace.open() as fh:
        out = subprocess.run([str(exe), str(inner)], stdin=fh, capture_output=True, text=True,
                             check=True).stdout.splitlines()
    rows = np.array([[float(v) for v in line.split()] for line in out[1:]])
    return rows[:, 1], rows[:, 2].astype(int)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--inner", type=int, default=10)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        csrc = fetch_daqp(work / "daqp")
        daqp_srcs = sorted((csrc / "src").glob("*.c"))
        for name, tuning, kind in tqdm(cases(), desc="cases"):
            ys, rs, active = record(tuning, kind, args.steps)
            trace = write_trace_file(work / "trace.txt", ys, rs)
            exes = {}
            for label, settings in (("C hildreth (accurate)", HildrethSettings()),
                                    ("C hildreth (paper)", HildrethSettings.paper()),
                                    ("C hildreth (fast)", HildrethSettings.fast())):
                res = generate(controller(tuning, settings), work / f"b_{len(exes)}")
                exes[label] = build(res, work / f"exe_{len(exes)}")
            res = generate(controller(tuning, HildrethSettings()), work / "b_daqp")
            exes[f"C with DAQP {DAQP_VERSION}"] = build(
                res, work / "exe_daqp", HERE / "hildreth_daqp.c", daqp_srcs, [csrc / "include"]
            )
            times = {k: [] for k in exes}
            iters = {}
            order = list(exes)
            rng = random.Random(0)
            for _ in range(args.rounds):
                rng.shuffle(order)
                for label in order:
                    t, it = run_exe(exes[label], trace, args.inner)
                    times[label].append(t)
                    iters[label] = it
            row = {}
            for label, ts in times.items():
                per_step = np.median(np.array(ts), axis=0)
                row[label] = {
                    "quiet_ns": float(np.median(per_step[~active])) if (~active).any() else None,
                    "active_ns": float(np.median(per_step[active])) if active.any() else None,
                    "all_ns": float(np.median(per_step)),
                    "max_iterations": int(iters[label].max()),
                }
            results[name] = {"active_steps": int(active.sum()), "steps": len(ys), **row}

    dq = f"C with DAQP {DAQP_VERSION}"
    print(f"\nper-step time in C, median over {args.rounds} alternating rounds of the best of "
          f"{args.inner} passes [ns]")
    for name, row in results.items():
        print(f"\n{name}: {row['active_steps']}/{row['steps']} active steps")
        for label in (*HILDRETH_LABELS, dq):
            r = row[label]
            q = "-" if r["quiet_ns"] is None else f"{r['quiet_ns']:.0f}"
            a = "-" if r["active_ns"] is None else f"{r['active_ns']:.0f}"
            print(f"  {label:24s} quiet {q:>8s}  active {a:>8s}  all {r['all_ns']:8.0f}  "
                  f"max iterations {r['max_iterations']}")
    goals = []
    for name, row in results.items():
        for cls, lim in (("quiet_ns", 1.0), ("active_ns", 2.0)):
            if row[dq][cls] is None:
                continue
            for label in HILDRETH_LABELS:
                v = row[label][cls] / row[dq][cls]
                goals.append((f"{name}: {label} / DAQP step, {cls[:-3]}", v, lim))
    n8, n32 = (results[c[0]] for c in cases()[2:])
    for label in (*HILDRETH_LABELS, dq):
        goals.append((f"{label}: Nc=32 / Nc=8, active", n32[label]["active_ns"]
                      / n8[label]["active_ns"], 4.0 if label != dq else None))
    print("\nratios (goal):")
    for k, v, lim in goals:
        verdict = "" if lim is None else f"  (≤ {lim}) {'met' if v <= lim else 'NOT met'}"
        print(f"  {k:78s} {v:7.2f}{verdict}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "codegen_benchmark.json").write_text(json.dumps(
        {"results": results, "ratios": [{"ratio": k, "measured": v, "goal_max": lim}
                                        for k, v, lim in goals]}, indent=2))
    print(f"\nwrote {args.out / 'codegen_benchmark.json'}")


if __name__ == "__main__":
    main()
