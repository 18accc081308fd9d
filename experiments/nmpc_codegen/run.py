"""The NMPC RTI step in generated C: agreement with the Python RTI and its step time.

Usage: ``python experiments/nmpc_codegen/run.py [--steps 300] [--repeats 20]``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from mpc_casadi.codegen import compile_nmpc, nmpc_condense
from mpc_casadi.codegen.nmpc_runtime import NMPC_FLAGS
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS, tank_simulator
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.shell.fallback import FallbackSettings


def make(Nc: int = 8) -> NMPCController:
    """README's nonlinear block (Np = 50, Nc = 8, DAQP), without the innovation gate."""
    s = NMPCSettings(Np=50, dt=0.1, Nc=Nc, output_weight=[20.0, 50.0], solver="rti")
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp",
                          x0=[0, 0, 0, 0, 0.7, 0.7], u0=[0.7, 0.7],
                          fallback=FallbackSettings(max_innovation=np.inf))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--expand", action="store_true",
                    help="the condensed QP as one SX graph (gcc -O3 takes about 80 s)")
    ap.add_argument("--keep", default=None, help="build in this folder and keep it")
    ap.add_argument("--Nc", type=int, default=8, help="moves (default 8; N = 50)")
    ap.add_argument("--condensing", default="auto", choices=("auto", *nmpc_condense.IMPLS),
                    help="the generated C step's condensing (auto: the size rule of "
                    "mpc_casadi.codegen.nmpc_condense.chosen_impl)")
    ap.add_argument("--warm-start", default="auto", choices=("auto", "on", "off"),
                    help="DAQP from the shifted working set in C (auto: "
                    "nmpc_condense.DAQP_WARM_START)")
    a = ap.parse_args()

    def forced() -> contextlib.AbstractContextManager:
        impl = None if a.condensing == "auto" else a.condensing
        warm = None if a.warm_start == "auto" else a.warm_start == "on"
        return nmpc_condense.forced(impl, warm)

    with forced():
        impl = nmpc_condense.chosen_impl(make(a.Nc).ocp)
        warm = nmpc_condense.warm_start(make(a.Nc).ocp)
    print("uptime:", os.popen("uptime").read().strip(), "| expand:", a.expand, "| Nc:", a.Nc,
          "| condensing:", impl, "| DAQP warm start:", warm)
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = a.keep or tmp_dir
        py, fresh = make(a.Nc), make(a.Nc)
        t0 = time.perf_counter()
        with forced():
            cc = compile_nmpc(fresh, Path(tmp) / "lib", expand=a.expand)
        print(f"generate + gcc -O3: {time.perf_counter() - t0:.1f} s wall")
        Z0, U0 = fresh.trajectory
        z0 = fresh.estimator.z_hat
        sp, sc = tank_simulator(), tank_simulator()
        yp, yc = sp.measure(), sc.measure()
        r = np.array([1.0, 0.0])
        tp, tc, worst, ys, its = [], [], 0.0, [], []
        for k in range(a.steps):  # two loops, each on its own plant; the order alternates
            ys.append(yc.copy())
            order = (0, 1) if k % 2 == 0 else (1, 0)
            for who in order:
                t = time.process_time()
                if who == 0:
                    up = py.make_step(yp, r)
                    tp.append(time.process_time() - t)
                else:
                    uc = cc.make_step(yc, r)
                    tc.append(time.process_time() - t)
                    its.append(cc.last_info["iterations"])
            worst = max(worst, float(np.max(np.abs(up - uc))))
            yp, yc = sp.make_step(up), sc.make_step(uc)
        print(f"closed loop, {a.steps} steps: max |u_python - u_C| = {worst:.2e}; "
              f"sources C qp={cc.counters.qp} shifted={cc.counters.shifted_plan} "
              f"hold={cc.counters.hold}, "
              f"Python qp={py.counters.qp} shifted={py.counters.shifted_plan} "
              f"hold={py.counters.hold}")
        print(f"DAQP iterations in C: median {np.median(its):.0f}, mean {np.mean(its):.1f}, "
              f"max {max(its)}, first 60 steps mean {np.mean(its[:60]):.1f}")
        mp, mc = 1e3 * np.median(tp[3:]), 1e3 * np.median(tc[3:])
        print(f"CPU per step (median): Python RTI {mp:.3f} ms, C step through Python "
              f"{1e3 * mc:.1f} µs, ratio {mp / mc:.1f}x")
        trace = Path(tmp) / "trace.txt"
        rows = [z0, fresh.u, Z0.reshape(-1), U0.reshape(-1)]
        rows += [np.r_[y, r] for y in ys]
        text = [" ".join(repr(float(v)) for v in row) for row in rows]
        text.insert(4, str(len(ys)))
        trace.write_text("\n".join(text) + "\n")
        exe = Path(tmp) / "nmpc_bench"  # the harness linked to the run time's library
        folder = cc.bundle.folder
        subprocess.run(["gcc", *NMPC_FLAGS, "-I", str(folder), str(folder / "nmpc_bench.c"),
                        str(cc.library), f"-Wl,-rpath,{cc.library.parent}", "-o", str(exe),
                        "-lm"], check=True)
        out = subprocess.run([str(exe), str(trace), str(a.repeats)], capture_output=True,
                             text=True, check=True).stdout.split("\n")
        u_bench = np.array([[float(v) for v in line.split()] for line in out[: len(ys)]])
        stats = dict(line.split() for line in out[len(ys):] if line.strip())
        med = float(stats["median_us"])
        goal = (f"; goal ≤ 100 µs (N = 50, Nc = 8): {'met' if med <= 100 else 'NOT met'}"
                if a.Nc == 8 else "")  # issue 19 sets the 100 µs goal at Nc = 8 only
        print(f"C loop (replayed trace, {stats['steps']} steps): median {med:.1f} µs CPU, "
              f"min {float(stats['min_us']):.1f} µs{goal}")
        replay = np.array(_inputs(cc, ys, r))
        print(f"C loop inputs vs the run time replayed on the same trace: max diff "
              f"{float(np.max(np.abs(u_bench - replay))):.1e}")
        size = subprocess.run(["size", str(cc.library)], capture_output=True, text=True)
        print("size of the shared library (text data bss dec):", size.stdout.split("\n")[1])
        print("uptime:", os.popen("uptime").read().strip())


def _inputs(cc, ys: list, r: np.ndarray) -> list:
    """The compiled run time's inputs on the measurement trace ``ys`` (after a reset)."""
    cc.reset()
    return [cc.make_step(y, r) for y in ys]


if __name__ == "__main__":
    main()
