"""CPU-time breakdown of a study case: controller build, plant build, controller and plant steps.

Runs the first ``--cases`` cases of ``tuning_random.toml`` in this process with the same
objects as the study runner and reports thread CPU time per part (robust to other load).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import mpc_casadi.studies as studies
from mpc_casadi.studies import Study
from mpc_casadi.studies.plant import case_simulator, plant_parameters
from mpc_casadi.studies.runner import build_controller

TOML = Path(studies.__file__).parent / "examples" / "tuning_random.toml"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cases", type=int, default=30)
    ap.add_argument("--plant-step", default="fused", choices=("fused", "c", "integrator"))
    args = ap.parse_args()
    study = replace(Study.from_toml(TOML), samples=args.cases)
    parts = {"controller build": 0.0, "plant build": 0.0, "controller steps": 0.0,
             "plant steps": 0.0}
    clock = time.thread_time
    for p in study.cases():
        t0 = clock()
        ctrl = build_controller(p)
        t1 = clock()
        sim = case_simulator(plant_parameters(p), depth_noise=0.01, pitch_noise_deg=0.2,
                             depth_offset=0.0, seed=1, u0=ctrl.u, plant_step=args.plant_step)
        t2 = clock()
        parts["controller build"] += t1 - t0
        parts["plant build"] += t2 - t1
        y = sim.measure()
        r = np.array([1.0, 0.0])
        tc = tp = 0.0
        for _ in range(600):
            a = clock()
            u = ctrl.make_step(y, r)
            b = clock()
            y = sim.make_step(u)
            tp += clock() - b
            tc += b - a
        parts["controller steps"] += tc
        parts["plant steps"] += tp
    total = sum(parts.values())
    per_case = total / args.cases
    print(f"{args.cases} cases, plant step {args.plant_step!r}: CPU per case {per_case:.4f} s")
    for k, v in parts.items():
        print(f"  {k:18s} {v / args.cases * 1e3:8.2f} ms/case  {100 * v / total:5.1f} %")


if __name__ == "__main__":
    main()
