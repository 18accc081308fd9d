"""Automatic tuning (optuna) of the Delphin2 NMPC at Np = 50 and of the linear onboard MPC.

Each trial runs the tank test (surface -> 1 m, 30 s) on 9 plants (nominal + the corners of
buoyancy x0.5-1.5, mass x0.8-1.2, drag x0.8-1.2) and scores the worst overshoot and settling
against the spec (<= 5 %, <= 10 s). The best tuning of each search is then checked on the 60 s
tank test of the robustness study on the same plants.

    python experiments/tuning/run.py [--quick] [--only nmpc,linear] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import pandas as pd

from mpc_casadi.studies import run_study
from mpc_casadi.studies.autotune import TuneSpec, run_tuning

HERE = Path(__file__).parent
SPECS = {
    "nmpc": HERE / "nmpc_np50.toml",
    "nmpc_nominal": HERE / "nmpc_np50_nominal.toml",
    "linear": HERE / "linear_onboard.toml",
}
CHECK_SET = HERE / "nmpc_np50.toml"  # the plant set every best tuning is checked on


def check(spec: TuneSpec, params: dict, out: Path, duration: float) -> pd.DataFrame:
    """The tuning ``params`` on every plant of the set, ``duration`` s tank test."""
    study = spec.study(params)
    study = replace(study, name=f"check_{spec.name}", scenario={
        "duration": duration, "setpoints": [list(p) for p in spec.scenario.setpoints]})
    res = run_study(study, out, scheduler="serial", progress=False, resume=False)
    cols = ["buoyancy_scale", "mass_scale", "drag_scale", "overshoot_pct", "settling_s",
            "at_limit_pct", "median_step_us", "error"]
    return res.table[[c for c in cols if c in res.table.columns]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="6 trials each, short check")
    ap.add_argument("--workers", type=int, default=1, help="parallel trials (Dask tasks)")
    ap.add_argument("--only", default="nmpc,nmpc_nominal,linear")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--trials", type=int, default=None, help="override the trials of each spec")
    args = ap.parse_args()
    summary: dict = {"load_before": os.getloadavg()[0]}
    for key in args.only.split(","):
        spec = TuneSpec.from_toml(SPECS[key])
        trials = 6 if args.quick else (args.trials or spec.trials)
        out = args.out / spec.name
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_tuning(spec, out, trials=trials, workers=args.workers)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        print(res)
        best = res.best(1).iloc[0]
        params = {k: (v.item() if hasattr(v, "item") else v)
                  for k, v in best[list(spec.search)].items()}
        robust = TuneSpec.from_toml(CHECK_SET)
        on_set = replace(spec, plants=robust.plants, plant_grid=robust.plant_grid)
        rows = {}
        for duration in ((25.0,) if args.quick else (25.0, 60.0)):
            t = check(on_set, params, out / f"check_{int(duration)}s", duration)
            print(f"\n{spec.name}: best tuning {params} on the plant set, {duration:g} s test")
            print(t.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
            nominal = t[(t["buoyancy_scale"] == 1.0) & t["mass_scale"].fillna(1.0).eq(1.0)]
            rows[f"{int(duration)}s"] = {
                "nominal_overshoot_pct": float(nominal["overshoot_pct"].iloc[0]),
                "nominal_settling_s": float(nominal["settling_s"].iloc[0]),
                "worst_overshoot_pct": float(t["overshoot_pct"].max()),
                "worst_settling_s": float(t["settling_s"].max())
                if t["settling_s"].notna().all() else float("nan"),
                "never_settled": int(t["settling_s"].isna().sum()),
            }
        summary[spec.name] = {
            "trials": len(res.table), "new_trials": res.n_new, "feasible": int(res.table[
                "feasible"].sum()), "pareto": int(res.table["pareto"].sum()),
            "best": params, "best_feasible": bool(best["feasible"]),
            "worst_in_search": {o: float(best[f"worst_{o}"]) for o in spec.objectives},
            "check": rows, "wall_s": wall, "cpu_s_this_process": cpu,
            "cpu_s_per_trial_median": float(res.table["cpu_s"].median()),
        }
        print(json.dumps(summary[spec.name], indent=2))
    summary["load_after"] = os.getloadavg()[0]
    args.out.mkdir(parents=True, exist_ok=True)
    name = "summary_quick" if args.quick else "summary_" + args.only.replace(",", "_")
    (args.out / f"{name}.json").write_text(json.dumps(summary, indent=2) + "\n")


if __name__ == "__main__":
    main()
