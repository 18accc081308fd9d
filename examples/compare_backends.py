"""Comparing QP backends on one problem: the same MPC QPs through every installed backend.

The controller of `linear_mpc_own_model.py` (a DC motor's angle, voltage limits ±6 V and ±1 V per
step) is run once; the QPs it solved are then given to every backend
(`mpc_casadi.qp.crossval.run_crossval`) and scored against an active-set reference: accuracy
(primal/dual residual and duality gap recomputed by the toolkit, at 1e-3/1e-6/1e-9), agreement
of the solutions, iterations and solve times. Then `mpc_casadi.sim.loop_compare` runs the closed
loop with a few backends and compares their trajectories (the `mpc-casadi compare` table).

Run:  python examples/compare_backends.py [--out DIR] [--all]
      (default results/examples/compare_backends; --all: every installed backend, slower)
"""

import argparse
import contextlib
import io
from pathlib import Path

import numpy as np

import mpc_casadi as mc
from mpc_casadi.qp.crossval import BackendSpec, run_crossval
from mpc_casadi.qp.solvers import available_backends
from mpc_casadi.sim.loop_compare import Scenario, compare_closed_loop, compare_legend

DT = 0.02
PLANT = mc.LinearModel(  # the DC motor of linear_mpc_own_model.py, discretised
    np.array([[0.0, 1.0], [0.0, -13.5]]), np.array([[0.0], [250.0]]), np.array([[1.0, 0.0]]),
    state_names=("angle", "speed"), input_names=("voltage",), output_names=("angle",),
).discretize(DT)
SETTINGS = mc.MPCSettings(Np=40, Nc=5, du_weight=0.02)
LIMITS = mc.InputConstraints(u_min=-6.0, u_max=6.0, du_min=-1.0, du_max=1.0)
FEW = ["hildreth", "osqp", "proxqp", "qpsolvers:daqp", "qpsolvers:quadprog", "qpsolvers:clarabel",
       "casadi:qpoases"]


def recorded_qps(steps: int = 40) -> list[mc.QPProblem]:
    """The QP of every step of a closed loop (state estimate, set-point, previous input)."""
    ctrl = mc.MPCController(PLANT, SETTINGS, LIMITS)
    x, problems = np.zeros(2), []
    for _ in range(steps):
        u_prev = ctrl.u.copy()
        u = ctrl.make_step(PLANT.C @ x, r=[2.0])
        problems.append(ctrl.formulation.problem(ctrl.log[-1].x_hat, np.array([2.0]), u_prev))
        x = PLANT.A @ x + PLANT.B @ u
    return problems


def main(out: Path, every: bool) -> None:
    """Run the example and write its files into ``out``."""
    quiet = contextlib.redirect_stdout(io.StringIO())  # some backends print banners
    with quiet:
        installed = available_backends()
    names = installed if every else [b for b in FEW if b in installed]
    print("installed backends:", ", ".join(installed))
    print("compared here:     ", ", ".join(names))

    problems = recorded_qps()
    with quiet:
        cv = run_crossval(problems, names, repeats=3)
    print()
    print(cv)  # summary lines
    print(cv.table())
    print("columns:")
    print(cv.legend())

    # the closed loop with each backend: same plant, same set-point, every trajectory compared
    scenario = Scenario(
        name="DC motor 0 → 2 rad",
        make_controller=lambda spec: mc.MPCController(PLANT, SETTINGS, LIMITS, backend=spec.name,
                                                      backend_settings=spec.settings),
        make_simulator=lambda: mc.Simulator(PLANT, DT, x0=[0.0, 0.0]),
        setpoint=[2.0],
        steps=60,
    )
    loop_names = [b for b in ("hildreth", "osqp", "qpsolvers:daqp") if b in installed]
    with quiet:
        cmp = compare_closed_loop(scenario, [BackendSpec.of(b) for b in loop_names])
    print()
    print(cmp.table())
    print("columns:")
    print(compare_legend())

    out.mkdir(parents=True, exist_ok=True)
    cv.plot().savefig(out / "crossval.png", dpi=110)
    cmp.plot().savefig(out / "closed_loop_compare.png", dpi=110)
    cv.to_frame().to_csv(out / "crossval_backends.csv", index=False)  # one row per backend
    cv.rows_frame().to_csv(out / "crossval_rows.csv", index=False)  # one row per QP and backend
    cmp.to_frame().to_csv(out / "closed_loop_compare.csv", index=False)
    print(f"wrote crossval.png, closed_loop_compare.png and three CSV files in {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/examples/compare_backends"))
    parser.add_argument("--all", action="store_true", help="every installed backend")
    args = parser.parse_args()
    main(args.out, args.all)
