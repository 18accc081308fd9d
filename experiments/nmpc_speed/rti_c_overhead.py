"""Where the ``rti-c`` step's time goes when called from Python (N = 50; Nc from the command line).

Usage: ``python experiments/nmpc_speed/rti_c_overhead.py [--Nc 8] [--steps 300]``. The
contender of ``run.py`` (same OCP, the tank test's plant) runs one closed loop; every step is
timed in CPU time two ways, their order alternating every two steps: the run time's
``make_step`` (screening, ctypes call, counters) and the bare ctypes call of ``nmpc_step`` on
a second compiled copy fed the same measurements; on every other step each of them runs right
after a step of the Python RTI (``rti``, its own plant), as in the interleaved
benchmark. Medians; printed with ``uptime``.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import run as speed

from mpc_casadi.delphin2.nmpc_study import PAPER_TANK_TEST
from mpc_casadi.delphin2.presets import CONTROL_PERIOD


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--Nc", type=int, default=8)
    ap.add_argument("--steps", type=int, default=300)
    a = ap.parse_args()
    print("uptime:", os.popen("uptime").read().strip())
    test = replace(PAPER_TANK_TEST, duration=a.steps * CONTROL_PERIOD)
    N = 50
    cc, raw, rti = (speed.build("rti-c", N, a.Nc, test), speed.build("rti-c", N, a.Nc, test),
                    speed.build("rti", N, a.Nc, test))
    sim, sim_rti = test.simulator(), test.simulator()
    y, y_rti = sim.measure(), sim_rti.measure()
    dp = ctypes.POINTER(ctypes.c_double)
    yb, rb, ub, ib = (np.zeros(raw._y.size), np.zeros(raw._r.size), np.zeros(raw._u.size),
                      np.zeros(6))
    ptr = [v.ctypes.data_as(dp) for v in (yb, rb, ub, ib)]
    t: dict[str, list[float]] = {k: [] for k in ("make_step", "bare call",
                                                 "make_step after rti", "bare call after rti")}
    for k in range(test.steps):
        r = test.setpoint(k * CONTROL_PERIOD)
        cold = k % 2 == 1
        if cold:
            u_rti = rti.make_step(y_rti, r)
            y_rti = sim_rti.make_step(u_rti)
        yb[: y.size], rb[:] = y, r
        for who in ((0, 1) if (k // 2) % 2 == 0 else (1, 0)):  # which one runs first
            if who == 0:
                c0 = time.process_time()
                u = cc.make_step(y, r)
                c1 = time.process_time()
            else:
                c2 = time.process_time()
                raw._lib.nmpc_step(ptr[0], 1, ptr[1], 1, ptr[2], ptr[3])
                c3 = time.process_time()
            if cold:
                u_rti = rti.make_step(y_rti, r)
                y_rti = sim_rti.make_step(u_rti)
        if k >= 3:
            suffix = " after rti" if cold else ""
            t["make_step" + suffix].append(c1 - c0)
            t["bare call" + suffix].append(c3 - c2)
        if np.max(np.abs(ub - u)) > 1e-12:
            raise RuntimeError(f"step {k}: the two compiled copies disagree")
        y = sim.make_step(u)
    print(f"N = {N}, Nc = {a.Nc}, {test.steps} steps; CPU µs per step (median): " + ", ".join(
        f"{k} {1e6 * float(np.median(v)):.1f}" for k, v in t.items()))
    print("uptime:", os.popen("uptime").read().strip())


if __name__ == "__main__":
    main()
