"""Generating, building and running the controller step in C, checked against Python.

`mpc_casadi.codegen.generate` writes the whole step of a linear MPC (observer, QP set-up,
Hildreth's procedure, fallback ladder, hard input clamp) as a static-memory C99 library with a
Makefile; `build_shared` compiles it with the host C compiler and `CompiledController` calls it
through ctypes. Both steps then get the same measurements in a closed loop and must give the same
inputs (the same operations in the same order: to rounding in double precision, to single
precision in float). `compile_controller` does all of this in one call and keeps the Python
controller's log and counters.

The controller is the DC motor's of `linear_mpc_own_model.py`. Needs a C compiler (gcc).

Run:  python examples/codegen_c_step.py [--out DIR]
      (default results/examples/codegen_c_step)
"""

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

import mpc_casadi as mc
from mpc_casadi.codegen import CompiledController, build_shared, compile_controller, generate

DT = 0.02
PLANT = mc.LinearModel(  # the DC motor of linear_mpc_own_model.py, discretised
    np.array([[0.0, 1.0], [0.0, -13.5]]), np.array([[0.0], [250.0]]), np.array([[1.0, 0.0]]),
).discretize(DT)


def controller() -> mc.MPCController:
    """The DC motor controller (Hildreth, condensed: what the C generator supports)."""
    return mc.MPCController(PLANT, mc.MPCSettings(Np=40, Nc=5, du_weight=0.02),
                            mc.InputConstraints(u_min=-6.0, u_max=6.0, du_min=-1.0, du_max=1.0))


def max_difference(ctrl: mc.MPCController, c_step, steps: int = 150) -> float:
    """Largest |u_C − u_Python| over a closed loop driven by the Python controller."""
    ctrl.reset()
    x, diff = np.zeros(2), 0.0
    for k in range(steps):
        r = [2.0 if k < 75 else -1.0]
        y = PLANT.C @ x
        u_py = ctrl.make_step(y, r)
        u_c = c_step.make_step(y, r)
        diff = max(diff, float(np.max(np.abs(u_py - u_c))))
        x = PLANT.A @ x + PLANT.B @ u_py
    return diff


def main(out: Path) -> int:
    """Run the example and write its files into ``out``."""
    if shutil.which("gcc") is None or shutil.which("make") is None:
        print("this example needs gcc and make on the PATH; nothing generated")
        return 0
    ctrl = controller()
    out.mkdir(parents=True, exist_ok=True)

    # 1. generate the bundle: sources, header, example program, Makefile, CMakeLists.txt
    bundle = generate(ctrl, out / "motor", prefix="motor", precision="double")
    print(f"generated {len(bundle.files)} files in {bundle.out_dir}: "
          + ", ".join(sorted(p.name for p in bundle.files)))
    print("dimensions:", bundle.dims)

    # 2. build it with its own Makefile and run the example program it contains
    subprocess.run(["make", "-s", "-C", str(bundle.out_dir)], check=True, capture_output=True)
    run = subprocess.run([str(bundle.out_dir / "motor_example")], check=True,
                         capture_output=True, text=True, timeout=60)
    print("motor_example says:", run.stdout.strip().splitlines()[0])

    # 3. as a shared library behind the Python interface, step by step against Python
    c_double = CompiledController(bundle, build_shared(bundle))
    print(f"double C vs Python: max |Δu| over 150 steps {max_difference(ctrl, c_double):.1e}")

    bundle_f = generate(ctrl, out / "motor_float", prefix="motorf", precision="float")
    c_float = CompiledController(bundle_f, build_shared(bundle_f))
    diff = max_difference(ctrl, c_float)
    print(f"float  C vs Python: max |Δu| over 150 steps {diff:.1e} V "
          f"({diff / 6.0:.1e} of the ±6 V range, float arithmetic)")

    # 4. the one-call version: same make_step, log and counters as the Python controller
    compiled = compile_controller(controller())
    res = mc.run_closed_loop(compiled, mc.Simulator(PLANT, DT, x0=[0.0, 0.0]), [2.0], 100)
    print("compile_controller closed loop:")
    print(res)
    res.plot(title="DC motor, controller step in generated C").savefig(out / "c_closed_loop.png",
                                                                       dpi=110)
    print(f"wrote {out / 'c_closed_loop.png'} and the bundles in {out}")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/examples/codegen_c_step"))
    sys.exit(main(parser.parse_args().out))
