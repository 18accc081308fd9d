"""HPIPM options on the structured RTI: preset mode and partial-condensing block size.

The same closed loop (Delphin2 tank test, Nc = N or 8) run by one structured RTI per HPIPM
setting, stepped together in one process (interleaved); reported: median CPU ms per step, the
median and largest iteration counts, the statuses after the toolkit's residual check and the
largest input difference to the default setting.

    python experiments/nmpc_speed/hpipm_options.py 200 200
"""
# ruff: noqa: E402

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import collections
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import run  # this experiment's contenders

from mpc_casadi.core.quiet import c_stdout_silenced
from mpc_casadi.delphin2.nmpc_study import PAPER_TANK_TEST
from mpc_casadi.delphin2.presets import CONTROL_PERIOD
from mpc_casadi.qp.solvers.hpipm_ import HpipmSettings

CONFIGS = {
    "default": HpipmSettings(),  # balance, tail after Nc condensed
    "no tail condensing": HpipmSettings(condense_tail=False),
    "speed": HpipmSettings(mode="speed"),
    "block 2": HpipmSettings(block_size=2),
    "block 4": HpipmSettings(block_size=4),
    "block 8": HpipmSettings(block_size=8),
    "plugin": HpipmSettings(direct=False),
}


def main(argv: list[str]) -> int:
    N, Nc = (int(v) for v in argv[:2])
    steps = int(argv[2]) if len(argv) > 2 else 60
    test = PAPER_TANK_TEST
    ctrls = {}
    with c_stdout_silenced():
        for name, settings in CONFIGS.items():
            ctrl = run.build("rti-structured", N, Nc, test)
            ctrl.backend_settings = settings
            ctrls[name] = ctrl
    sims = {k: test.simulator() for k in ctrls}
    ys = {k: sims[k].measure() for k in ctrls}
    cpu: dict[str, list[float]] = collections.defaultdict(list)
    us: dict[str, list[np.ndarray]] = collections.defaultdict(list)
    names = list(ctrls)
    for k in range(steps):
        r = test.setpoint(k * CONTROL_PERIOD)
        for name in names[k % len(names):] + names[: k % len(names)]:
            t0 = time.process_time()
            with c_stdout_silenced():
                u = ctrls[name].make_step(ys[name], r)
            cpu[name].append(time.process_time() - t0)
            us[name].append(u)
            ys[name] = sims[name].make_step(u)
    ref = np.array(us[names[0]])
    print(f"N = {N}, Nc = {Nc}, {steps} steps; load: {run.uptime()}")
    for name, ctrl in ctrls.items():
        st = collections.Counter(rec.status.value for rec in ctrl.log)
        it = [rec.iterations for rec in ctrl.log]
        print(f"  {name:18s} {1e3 * np.median(cpu[name][3:]):7.3f} ms  iterations median "
              f"{np.median(it):4.1f} max {max(it):3d}  {dict(st)}  max |Δu| to default "
              f"{np.max(np.abs(np.array(us[name]) - ref)):.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
