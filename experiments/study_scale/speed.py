"""Study speed: CPU per tank test, the controller step's share, 1000 tests on one core, 2 cores.

Contenders, in this process, serial, CPU time (``time.process_time``):

- ``compiled``: ``onboard_monte_carlo.toml`` (1000 tank tests of the flown controller on a
  Latin hypercube of vehicles, 600 steps each); ``controller_step = "auto"`` compiles the
  shared controller once (its build is inside the figure);
- ``python``: the first ``--python-cases`` of the same study with the Python step;
- ``random_tunings``: ``tuning_random.toml`` (every case another tuning: auto keeps the Python
  step, a compile per case would cost more than it saves), first ``--python-cases``;
- parallel: a plain ``multiprocessing.Pool(2)`` CPU burn against the same burn serially (the
  machine's 2-process baseline), then the Dask ``processes`` scheduler with 2 workers against
  serial on the first ``--parallel-cases`` cases: efficiency = study speed-up / baseline speed-up.

    python experiments/study_scale/speed.py [--cases 1000] [--python-cases 200]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import time
from dataclasses import replace
from pathlib import Path

import mpc_casadi.studies as studies
from mpc_casadi.studies import Study, run_study

HERE = Path(__file__).parent
EX = Path(studies.__file__).parent / "examples"


def _run(label: str, study: Study, out: Path, **kw) -> dict:
    load0 = os.getloadavg()[0]
    c0, t0 = time.process_time(), time.perf_counter()
    res = run_study(study, out / label, resume=False, progress=False, **kw)
    cpu, wall = time.process_time() - c0, time.perf_counter() - t0
    t = res.table
    row = {
        "contender": label, "cases": len(t), "failed": res.n_failed,
        "process_cpu_s": round(cpu, 2), "wall_s": round(wall, 2),
        "cpu_per_case_ms": round(1e3 * cpu / len(t), 2),
        "case_cpu_median_ms": round(1e3 * float(t["cpu_s"].median()), 2),
        "controller_share_pct": round(
            100 * float(t["controller_cpu_s"].sum() / t["cpu_s"].sum()), 1),
        "plant_share_pct": round(100 * float(t["plant_cpu_s"].sum() / t["cpu_s"].sum()), 1),
        "controller_step": {k: int(v) for k, v in t["controller_step"].value_counts().items()},
        "cores_used": round(res.cores_used, 3), "load_before": load0,
        "load_after": os.getloadavg()[0],
    }
    print(json.dumps(row, default=str), flush=True)
    return row


def _burn(n: int) -> float:
    c0 = time.process_time()
    x = 0.0
    for i in range(n):
        x += (i % 7) * 0.5
    return time.process_time() - c0


def _baseline(n: int = 4_000_000, jobs: int = 8) -> dict:
    t0 = time.perf_counter()
    for _ in range(jobs):
        _burn(n)
    serial = time.perf_counter() - t0
    with multiprocessing.Pool(2) as pool:
        t0 = time.perf_counter()
        pool.map(_burn, [n] * jobs)
        par = time.perf_counter() - t0
    return {"serial_s": round(serial, 2), "pool2_s": round(par, 2),
            "speedup": round(serial / par, 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--python-cases", type=int, default=200)
    ap.add_argument("--parallel-cases", type=int, default=200)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "speed")
    args = ap.parse_args()
    mc = Study.from_toml(EX / "onboard_monte_carlo.toml")
    rnd = Study.from_toml(EX / "tuning_random.toml")
    rows = [
        _run("compiled", replace(mc, samples=args.cases), args.out, scheduler="serial"),
        _run("python", replace(mc, samples=args.python_cases, controller_step="python"),
             args.out, scheduler="serial"),
        _run("random_tunings", replace(rnd, samples=args.python_cases), args.out,
             scheduler="serial"),
    ]
    base = _baseline()
    print("plain 2-process baseline:", json.dumps(base))
    small = replace(mc, samples=args.parallel_cases)
    ser = _run("parallel_serial", small, args.out, scheduler="serial")
    par = _run("parallel_processes2", small, args.out, scheduler="processes", workers=2)
    speedup = ser["wall_s"] / par["wall_s"]
    parallel = {"baseline": base, "study_speedup": round(speedup, 3),
                "efficiency_vs_baseline": round(speedup / base["speedup"], 3)}
    print("parallel:", json.dumps(parallel))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "speed.json").write_text(json.dumps(
        {"rows": [*rows, ser, par], "parallel": parallel, "cpu_count": os.cpu_count()},
        indent=2, default=str) + "\n")
    c = rows[0]
    print(f"\n1000-test figure: {c['cases']} tank tests in {c['process_cpu_s']:.1f} s of CPU on "
          f"1 core (serial, {os.cpu_count()} cores on the machine); controller step "
          f"{c['controller_share_pct']} % of the case CPU ({c['controller_step']})")


if __name__ == "__main__":
    main()
