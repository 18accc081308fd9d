"""Long fuzz of the generated NMPC C step under ASan/UBSan: garbage y and r straight into C.

Builds the RTI step of the Delphin2 NMPC of issue 19 (N = 50, Nc = 8, DAQP, no innovation
gate; the default EKF and state feedback) with ``csrc/nmpc_fuzz.c`` and
``-fsanitize=address,undefined``, runs it for ``--steps`` steps per build and measurement
spread, and prints the harness's counts. Any limit violation, bad info or sanitizer report
fails the run (non-zero exit).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mpc_casadi.codegen import SANITIZE_FLAGS
from mpc_casadi.codegen.nmpc_bundle import build_nmpc_harness
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.shell.fallback import FallbackSettings

ENV = {"ASAN_OPTIONS": "detect_leaks=1:abort_on_error=1", "UBSAN_OPTIONS": "print_stacktrace=1"}


def controller(estimator: str) -> NMPCController:
    """The issue-19 NMPC (the experiments/nmpc_codegen set-up) with the given estimator."""
    s = NMPCSettings(Np=50, dt=0.1, Nc=8, output_weight=[20.0, 50.0], solver="rti")
    kw = {"estimator": "state"} if estimator == "state" else {}
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp",
                          x0=[0, 0, 0, 0, 0.7, 0.7], u0=[0.7, 0.7],
                          fallback=FallbackSettings(max_innovation=np.inf), **kw)


def screened(steps: int, seed: int) -> None:
    """The same kind of input through the screened API: compiled step against the Python RTI.

    y and r drawn in ±1 every step, each entry NaN / ±5e11 / +inf with 1 % probability each;
    ``CompiledNMPC.make_step`` and ``NMPCController.make_step`` side by side.
    """
    from mpc_casadi.codegen import compile_controller

    cc, py = compile_controller(controller("ekf")), controller("ekf")
    rng = np.random.default_rng(seed)

    def draw() -> float:
        p = rng.uniform()
        if p < 0.01:
            return float("nan")
        if p < 0.02:
            return 1e12 * (rng.uniform() - 0.5)
        if p < 0.03:
            return float("inf")
        return rng.uniform(-1.0, 1.0)

    worst = 0.0
    for _ in range(steps):
        y, r = np.array([draw(), draw()]), np.array([draw(), draw()])
        worst = max(worst, float(np.max(np.abs(py.make_step(y, r) - cc.make_step(y, r)))))
    print(f"screened, {steps} steps: max |u_py - u_C| = {worst:.3g}; counters equal: "
          f"{cc.counters == py.counters}; C: {cc.counters}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=60_000)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--reset-every", type=int, default=2000)
    ap.add_argument("--spreads", default="0.1,1.0", help="measurement spreads (comma-separated)")
    ap.add_argument("--screened-steps", type=int, default=0,
                    help="also compare the compiled and Python steps through make_step")
    ap.add_argument("--only-screened", action="store_true")
    args = ap.parse_args()
    if args.screened_steps:
        screened(args.screened_steps, 3)
        if args.only_screened:
            return 0
    failed = 0
    with tempfile.TemporaryDirectory() as d:
        for est in ("ekf", "state"):
            t0 = time.perf_counter()
            exe = build_nmpc_harness(controller(est), Path(d) / est, "nmpc_fuzz.c",
                                     extra_flags=SANITIZE_FLAGS, opt="-O1")
            print(f"{est}: built in {time.perf_counter() - t0:.0f} s", flush=True)
            for spread in args.spreads.split(","):
                t0 = time.perf_counter()
                proc = subprocess.run(
                    [str(exe), str(args.steps), str(args.seed), str(args.reset_every), spread],
                    capture_output=True, text=True, env=ENV, check=False,
                )
                counts = " ".join(proc.stdout.split())
                print(f"{est} y_spread {spread}: exit {proc.returncode} "
                      f"({time.perf_counter() - t0:.0f} s): {counts}", flush=True)
                if proc.returncode != 0 or proc.stderr.strip():
                    failed += 1
                    print(proc.stderr[-3000:], file=sys.stderr)
    print("flags: DAQP exit flags (1 optimal, 2 soft optimal, 4 optimal inexact, -1 infeasible, "
          "-4 iteration limit, -5 nonconvex, ...; 0: no QP this step)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
