"""Where the structured RTI (HPIPM direct) overtakes the condensed RTI (DAQP) as Nc grows.

The two default-budget contenders of ``run.py`` (``rti``, ``rti-structured``), stepped together
on the same Delphin2 closed loop (interleaved, rotating order), at one horizon and several
move counts; CPU and wall medians per step. Used for the ``formulation="auto"`` rule
(:data:`mpc_casadi.nmpc.structured.AUTO_MOVES_PER_STATE_DIRECT`).

``python experiments/nmpc_speed/crossover.py [N] [Nc,Nc,...] [steps]``
"""
# ruff: noqa: E402  (the thread limits below must be set before numpy is imported)

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import importlib.util
import sys
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).parent
_spec = importlib.util.spec_from_file_location("nmpc_speed_run", HERE / "run.py")
run = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(run)


def main(argv: list[str]) -> int:
    N = int(argv[0]) if argv else 50
    moves = [int(v) for v in argv[1].split(",")] if len(argv) > 1 else [8, 12, 16, 20, 25,
                                                                        35, 50]
    steps = int(argv[2]) if len(argv) > 2 else 40
    test = replace(run.PAPER_TANK_TEST, duration=steps * run.CONTROL_PERIOD)
    names = ["rti", "rti-structured"]
    print(f"N = {N}, {steps} steps per point; load at start: {run.uptime()}")
    print(f"{'Nc':>4s} {'moves':>5s}  {'rti CPU':>8s} {'wall':>6s}  {'struct CPU':>10s} "
          f"{'wall':>6s}  struct/rti (CPU, wall)  statuses")
    for Nc in moves:
        res = run.lockstep(names, N, Nc, test)
        res.pop("_controllers")
        a, b = res["rti"], res["rti-structured"]
        print(f"{Nc:4d} {2 * Nc:5d}  {a['cpu_ms']:8.3f} {a['wall_ms']:6.3f}  "
              f"{b['cpu_ms']:10.3f} {b['wall_ms']:6.3f}  "
              f"{b['cpu_ms'] / a['cpu_ms']:.2f}, {b['wall_ms'] / a['wall_ms']:.2f}  "
              f"{a['statuses']} {b['statuses']}")
    print(f"load at end: {run.uptime()}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
