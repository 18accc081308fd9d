"""Generated C step time vs the Python make_step and vs DAQP on the same condensed QPs.

C time: measured inside C (harness_bench.c, clock_gettime(CLOCK_MONOTONIC) around 600 steps,
repeated; best pass reported per step, gcc -O2 on the host). Python: time.perf_counter around
each make_step. DAQP: its own reported solve_time for each step's QP (setup excluded).
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from mpc_casadi.codegen import build_executable, generate, write_trace_file
from mpc_casadi.codegen.verify import record
from mpc_casadi.models.delphin2_mpc import ONBOARD, PAPER_FIG2, delphin2_controller

PRESETS = {"onboard": ONBOARD, "fig2": PAPER_FIG2}


def c_time(ctrl, tr, precision: str, work: Path, repeat: int) -> float:
    res = generate(ctrl, work / f"b_{precision}", precision=precision)
    exe = build_executable(res, "harness_bench.c", work / f"bench_{precision}")
    trace = write_trace_file(work / "trace.txt", tr.y, tr.r)
    out = subprocess.run([str(exe), str(repeat)], stdin=trace.open(), capture_output=True,
                         text=True, check=True).stdout.split()
    return float(out[out.index("best_ns") + 1]) * 1e-9


def python_time(ctrl, tr) -> tuple[float, list]:
    ctrl.reset()
    times, problems = [], []
    for y, r in zip(tr.y, tr.r, strict=True):
        t0 = time.perf_counter()
        ctrl.make_step(y, r)
        times.append(time.perf_counter() - t0)
        problems.append(ctrl.backend.problem)
    return float(np.median(times)), problems


def daqp_time(problems) -> tuple[float, float]:
    import daqp

    solve, setup = [], []
    for p in problems:
        m = p.G.shape[0]
        _x, _f, flag, info = daqp.solve(
            np.ascontiguousarray(p.P), np.ascontiguousarray(p.q), np.ascontiguousarray(p.G),
            np.ascontiguousarray(p.h), np.full(m, -1e30), np.zeros(m, dtype=np.int32),
        )
        if flag < 1:
            raise RuntimeError(f"DAQP exit flag {flag}")
        solve.append(info["solve_time"])
        setup.append(info["setup_time"])
    return float(np.median(solve)), float(np.median(setup))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=50)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        for name, tuning in PRESETS.items():
            ctrl = delphin2_controller(tuning)
            tr = record(ctrl, 600)
            t_py, problems = python_time(ctrl, tr)
            t_c = c_time(ctrl, tr, "double", work, args.repeat)
            t_cf = c_time(ctrl, tr, "float", work, args.repeat)
            t_dq, t_dq_setup = daqp_time(problems)
            print(f"{name}: C double step {t_c * 1e6:.2f} us, C float step {t_cf * 1e6:.2f} us, "
                  f"Python make_step (median) {t_py * 1e6:.1f} us, "
                  f"DAQP solve (median, own timer) {t_dq * 1e6:.2f} us "
                  f"(+ setup {t_dq_setup * 1e6:.2f} us)")
            print(f"  ratios: Python/C = {t_py / t_c:.0f}x, DAQP solve/C step = {t_dq / t_c:.2f}x, "
                  f"(DAQP solve+setup)/C step = {(t_dq + t_dq_setup) / t_c:.2f}x, "
                  f"iterations max {int(tr.iterations.max())}")


if __name__ == "__main__":
    main()
