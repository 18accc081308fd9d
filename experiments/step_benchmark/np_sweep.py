"""Np independence of the Python controller step (onboard preset, Hildreth accurate settings)."""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from mpc_casadi.delphin2.presets import ONBOARD, delphin2_controller, tank_simulator
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.sim.closed_loop import run_closed_loop


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    ref = delphin2_controller(ONBOARD)
    run = run_closed_loop(ref, tank_simulator(seed=0, u0=ref.u), [1.0, 0.0], args.steps)
    horizons = (25, 50, 100, 200, 400)
    ctrls = {n: delphin2_controller(replace(ONBOARD, Np=n), backend_settings=HildrethSettings())
             for n in horizons}
    times = {n: np.empty((args.repeats, args.steps)) for n in horizons}
    for rep in tqdm(range(args.repeats), desc="Np sweep"):
        for n, c in ctrls.items():  # interleaved: every horizon in every repeat
            c.reset()
            for k, (y, r) in enumerate(zip(run.y_meas, run.r, strict=True)):
                t0 = time.perf_counter()
                c.make_step(y, r)
                times[n][rep, k] = time.perf_counter() - t0
    med = {n: float(np.median(np.median(t, axis=0))) * 1e6 for n, t in times.items()}
    for n, t in med.items():
        print(f"Np={n:4d}: median step {t:7.1f} µs")
    print(f"ratio Np=400 / Np=25: {med[400] / med[25]:.2f}")


if __name__ == "__main__":
    main()
