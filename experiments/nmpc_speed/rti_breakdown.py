"""Where a default RTI step goes: CPU time per part, alone or interleaved with IPOPT.

The controller's methods are wrapped with ``time.process_time`` (the wrappers add about 1 µs
each); medians over the steps after the first three of the paper's tank test. With
``--with ipopt`` the toolkit's IPOPT controller steps its own loop before every RTI step (as
in ``run.lockstep``), so the RTI starts each step on caches that IPOPT has used.

    python experiments/nmpc_speed/rti_breakdown.py --N 50 --Nc 8 [--with ipopt]
"""
# ruff: noqa: E402  (the thread limits below must be set before numpy is imported)

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import run  # this experiment's contenders

from mpc_casadi.core.quiet import c_stdout_silenced


def instrument(ctrl: Any, times: dict[str, list[float]]) -> None:
    """Wrap the parts of an RTI step with CPU timers (in place)."""
    pt = time.process_time

    def wrap(obj: Any, name: str, label: str) -> None:
        f = getattr(obj, name)

        def timed(*a: Any, **k: Any) -> Any:
            t0 = pt()
            out = f(*a, **k)
            times.setdefault(label, []).append(pt() - t0)
            return out

        setattr(obj, name, timed)

    ocp = ctrl.ocp
    wrap(ocp, "linearize", "linearisation (CasADi call + unpacking)")
    wrap(ocp, "condensed", "condensing (Python + C call)")
    kernel = ocp._kernel()
    if kernel:
        wrap(kernel, "run", "  of which the C condensing call")
    wrap(ctrl.estimator, "predict", "EKF predict")
    wrap(ctrl.estimator, "correct", "EKF correct")
    wrap(ctrl, "_shift_guess", "guess shift")
    wrap(ctrl, "_make_record", "step record")
    wrap(ctrl, "_prepare", "preparation total")
    wrap(ctrl, "_solve", "feedback solve total (QP update, solve, check, step)")
    new_backend = ctrl._new_backend

    def backend(problem: Any) -> Any:
        t0 = pt()
        b = new_backend(problem)
        times.setdefault("QP backend construction", []).append(pt() - t0)
        wrap(b, "update", "QP update")
        wrap(b, "solve", "QP solve + toolkit residual check")
        return b

    ctrl._new_backend = backend


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--N", type=int, default=50)
    ap.add_argument("--Nc", type=int, default=8)
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--with", dest="other", default=None, help="a contender run.py knows")
    args = ap.parse_args(argv)
    test = replace(run.PAPER_TANK_TEST, duration=args.duration)
    ctrl = run.build("rti", args.N, args.Nc, test)
    other = None
    if args.other:
        with c_stdout_silenced():
            other = run.build(args.other, args.N, args.Nc, test)
    times: dict[str, list[float]] = {}
    instrument(ctrl, times)
    sim, sim2 = test.simulator(), test.simulator()
    y, y2 = sim.measure(), sim2.measure()
    steps = []
    for k in range(test.steps):
        r = test.setpoint(k * run.CONTROL_PERIOD)
        if other is not None:
            with c_stdout_silenced():
                u2 = other.make_step(y2, r)
            y2 = sim2.make_step(u2)
        t0 = time.process_time()
        u = ctrl.make_step(y, r)
        steps.append(time.process_time() - t0)
        y = sim.make_step(u)
    print(f"# N = {args.N}, Nc = {args.Nc}, {test.steps} steps, "
          f"{'interleaved with ' + args.other if args.other else 'alone'}; load: {run.uptime()}")
    for label, v in times.items():
        print(f"  {label:55s} {np.median(v[3:]) * 1e6:8.1f} µs")
    print(f"  {'whole make_step (with the wrappers)':55s} {np.median(steps[3:]) * 1e6:8.1f} µs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
