"""1000 closed-loop tank tests (600 steps each): serial vs Dask schedulers, wall time, cores used.

The study is ``mpc_casadi/studies/examples/tuning_random.toml``: random Np, R̄, Q_pitch and a
random plant (buoyancy ×0.5–1.5, mass ×0.8–1.2), 60 s each. Contenders run one after another in
this process, in the order given; each writes into a fresh folder (no resume).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import mpc_casadi.studies as studies
from mpc_casadi.studies import Study, run_study

HERE = Path(__file__).parent
TOML = Path(studies.__file__).parent / "examples" / "tuning_random.toml"


def _measure(label: str, study: Study, out: Path, **kw) -> dict:
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = run_study(study, out / label, resume=False, progress=True, **kw)
    wall = time.perf_counter() - t0
    t = res.table
    row = {
        "contender": label,
        "cases": res.n_cases,
        "failed": res.n_failed,
        "wall_s": round(wall, 2),
        "study_wall_s": round(res.wall_s, 2),
        "cores_used": round(res.cores_used, 3),
        "worker_cpu_s": round(res.execution.worker_cpu_s, 2),
        "case_cpu_s_sum": round(res.case_cpu_s, 2),
        "case_cpu_s_median": round(float(t["cpu_s"].median()), 4),
        "median_step_us": round(float(t["median_step_us"].median()), 1),
        "cases_per_s": round(res.n_cases / wall, 2),
        "load_1min_before": round(load0, 2),
        "load_1min_after": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(row))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--cases", type=int, default=1000, help="cases of the Dask contenders")
    ap.add_argument("--serial-cases", type=int, default=100, help="cases of the serial runs")
    ap.add_argument(
        "--contenders",
        default="serial_integrator,serial,processes,local,cluster",
        help="comma-separated: serial_integrator (today's plant step), serial, threads, "
        "processes, local (run_study's LocalCluster), cluster (an existing 2-worker "
        "LocalCluster reached over TCP)",
    )
    ap.add_argument("--repeats", type=int, default=1, help="rounds of all contenders, interleaved")
    args = ap.parse_args()
    base = replace(Study.from_toml(TOML), samples=args.cases)
    small = replace(base, samples=args.serial_cases)
    rows = []
    order = [c for _ in range(args.repeats) for c in args.contenders.split(",")]
    for c in order:
        if c == "serial_integrator":
            rows.append(
                _measure(c, replace(small, plant_step="integrator"), args.out, scheduler="serial")
            )
        elif c == "serial":
            rows.append(_measure(c, small, args.out, scheduler="serial"))
        elif c in ("threads", "processes", "local"):
            rows.append(_measure(c, base, args.out, scheduler=c, workers=2))
        elif c == "cluster":
            from distributed import LocalCluster

            with LocalCluster(
                n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=":0",
            ) as cluster:
                rows.append(_measure(c, base, args.out, scheduler=cluster.scheduler_address))
        else:
            raise SystemExit(f"unknown contender {c!r}")
    args.out.mkdir(parents=True, exist_ok=True)
    info = {"cpu_count": os.cpu_count(), "rows": rows}
    (args.out / "timing.json").write_text(json.dumps(info, indent=2))
    print(f"{'contender':18}{'cases':>7}{'wall s':>9}{'cases/s':>9}{'cores':>7}"
          f"{'cpu/case s':>12}{'step µs':>9}{'load':>7}")
    for r in rows:
        print(f"{r['contender']:18}{r['cases']:>7}{r['wall_s']:>9.1f}{r['cases_per_s']:>9.2f}"
              f"{r['cores_used']:>7.2f}{r['case_cpu_s_median']:>12.4f}{r['median_step_us']:>9.1f}"
              f"{r['load_1min_before']:>7.1f}")
    print(f"wrote {args.out / 'timing.json'}")


if __name__ == "__main__":
    main()
