"""Generated C steps vs the same step with DAQP's C solver, on the host (one run, ratios).

Every executable is a generated controller bundle (observer, q/h update, QP, residual check,
fallback ladder, clamp) compiled with ``gcc -O2``: the Hildreth variant at three settings, the
``daqp`` variant (DAQP's vendored C behind the toolkit's glue, static workspaces), and the peer,
the Hildreth bundle whose ``hildreth.c`` is replaced by ``hildreth_daqp.c`` (DAQP 0.11.0's C
solver with its own allocating setup, q/h updated in place, its working set kept as warm
start). DAQP's C sources are the ones vendored in ``mpc_casadi/codegen/daqp_csrc`` (from the
``daqp-0.11.0`` sdist). ``bench_steps.c`` replays a recorded closed loop ``--inner`` times and
reports each step's best time (``clock_gettime`` inside C); the executables run in alternation
``--rounds`` times and a step's time is the median over the rounds. Steps are "active" when the
Python reference (Hildreth, fast preset) needed sweeps, "quiet" otherwise.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import subprocess
import tempfile
from dataclasses import replace
from importlib import resources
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
VARIANT = "C daqp variant (generated)"


def daqp_sources(tmp: Path) -> Path:
    """DAQP's vendored C (headers and sources in one folder), copied into ``tmp``."""
    src = Path(resources.files("mpc_casadi.codegen").joinpath("daqp_csrc"))
    dst = tmp / "daqp_csrc"
    shutil.copytree(src, dst)
    return dst


def cases():
    """(name, tuning, kind, Hildreth presets) of the benchmarked controllers (dives: the
    constrained-dive trace; the accurate preset takes ~10 ms a step at 256 rows, the paper
    preset ~5 ms at 512: left out there)."""
    every = ("accurate", "paper", "fast")
    return [
        ("onboard (Nc=8, first move limited)", ONBOARD, "step", every),
        ("PAPER_FIG2 (Nc=8, first move limited)", PAPER_FIG2, "step", every),
        ("dive, all-move limits, Nc=8 (64 rows)", AGGRESSIVE, "dive", every),
        ("dive, all-move limits, Nc=32 (256 rows)", replace(AGGRESSIVE, Nc=32), "dive",
         ("paper", "fast")),
        ("dive, all-move limits, Np=Nc=64 (512 rows)", replace(AGGRESSIVE, Np=64, Nc=64),
         "dive", ("fast",)),
    ]


def controller(tuning, settings, backend="hildreth"):
    return delphin2_controller(replace(tuning, backend=backend), backend_settings=settings,
                               fallback=FallbackSettings())


def record(tuning, kind, steps):
    """Measurements, set-points and active-step mask of the Python reference (fast preset)."""
    ctrl = controller(tuning, HildrethSettings.fast())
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
    ap.add_argument("--large-steps", type=int, default=300,
                    help="steps of the 512-row dive (default: %(default)s)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--inner", type=int, default=10)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    args = ap.parse_args()
    results: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        csrc = daqp_sources(work)
        daqp_srcs = sorted(csrc.glob("*.c"))
        for name, tuning, kind, keep in tqdm(cases(), desc="cases"):
            large = "512" in name
            ys, rs, active = record(tuning, kind, args.large_steps if large else args.steps)
            trace = write_trace_file(work / "trace.txt", ys, rs)
            exes = {}
            presets = (("C hildreth (accurate)", HildrethSettings()),
                       ("C hildreth (paper)", HildrethSettings.paper()),
                       ("C hildreth (fast)", HildrethSettings.fast()))
            for label, settings in presets:
                if label.split("(")[1][:-1] not in keep:
                    continue
                res = generate(controller(tuning, settings), work / f"b_{len(exes)}")
                exes[label] = build(res, work / f"exe_{len(exes)}")
            res = generate(controller(tuning, None, "daqp"), work / "b_variant", variant="daqp")
            exes[VARIANT] = build(res, work / "exe_variant", vendor=res.vendor_sources)
            res = generate(controller(tuning, HildrethSettings()), work / "b_daqp")
            exes[f"C with DAQP {DAQP_VERSION}"] = build(
                res, work / "exe_daqp", HERE / "hildreth_daqp.c", daqp_srcs, [csrc]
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
        for label in (*HILDRETH_LABELS, VARIANT, dq):
            if label not in row:
                continue
            r = row[label]
            q = "-" if r["quiet_ns"] is None else f"{r['quiet_ns']:.0f}"
            a = "-" if r["active_ns"] is None else f"{r['active_ns']:.0f}"
            print(f"  {label:28s} quiet {q:>9s}  active {a:>9s}  all {r['all_ns']:9.0f}  "
                  f"max iterations {r['max_iterations']}")
    goals = []
    for name, row in results.items():
        rows_64_256 = "64 rows" in name or "256 rows" in name
        for cls in ("quiet_ns", "active_ns"):
            if row[dq][cls] is None:
                continue
            lim = (1.0 if cls == "quiet_ns" else 1.2) if rows_64_256 else None
            goals.append((f"{name}: {VARIANT} / DAQP step, {cls[:-3]}",
                          row[VARIANT][cls] / row[dq][cls], lim))
            for label in HILDRETH_LABELS:
                if label in row:
                    goals.append((f"{name}: {label} / DAQP step, {cls[:-3]}",
                                  row[label][cls] / row[dq][cls], None))
    dives = [results[c[0]] for c in cases() if c[2] == "dive"]
    n8, n32, n64 = dives
    for label in ("C hildreth (fast)", VARIANT, dq):
        goals.append((f"{label}: Nc=32 / Nc=8, active",
                      n32[label]["active_ns"] / n8[label]["active_ns"], None))
        goals.append((f"{label}: Np=Nc=64 / Nc=8, active",
                      n64[label]["active_ns"] / n8[label]["active_ns"], None))
    print("\nratios (goal):")
    for k, v, lim in goals:
        verdict = "" if lim is None else f"  (≤ {lim}) {'met' if v <= lim else 'NOT met'}"
        print(f"  {k:90s} {v:7.2f}{verdict}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "codegen_benchmark.json").write_text(json.dumps(
        {"results": results, "ratios": [{"ratio": k, "measured": v, "goal_max": lim}
                                        for k, v, lim in goals]}, indent=2))
    print(f"\nwrote {args.out / 'codegen_benchmark.json'}")


if __name__ == "__main__":
    main()
