"""Linear MPC on your own model: a DC motor's shaft angle, with voltage limits and a model error.

The motor (armature inductance neglected): J θ'' = −b θ' + K i, i = (V − K θ') / R, so
θ'' = −(b/J + K²/(J R)) θ' + K/(J R) V. States: angle θ [rad], speed ω [rad/s]; input: the
voltage V [V], limited to ±6 V and ±1 V per 20 ms step; output: the angle.

The controller is designed on the nominal motor; the simulated motor carries a 40 % heavier load
(J) and 50 % more friction (b). The augmented (integrating) model of Wang's MPC still brings the
angle to its set-point without offset.

Run:  python examples/linear_mpc_own_model.py [--out DIR]
      (default results/examples/linear_mpc_own_model)
"""

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

import mpc_casadi as mc


def dc_motor(J=1e-4, b=1e-4, K=0.05, R=2.0):
    """Continuous DC motor model (J kg m², b N m s, K N m/A, R Ω) as A, B, C."""
    return mc.LinearModel(
        A=np.array([[0.0, 1.0], [0.0, -(b / J + K**2 / (J * R))]]),
        B=np.array([[0.0], [K / (J * R)]]),
        C=np.array([[1.0, 0.0]]),
        state_names=("angle", "speed"),
        input_names=("voltage",),
        output_names=("angle",),
    )


def main(out: Path) -> None:
    """Run the example and write its files into ``out``."""
    dt = 0.02  # control period [s]
    nominal = dc_motor().discretize(dt)  # exact zero-order hold
    heavier = dc_motor(J=1.4e-4, b=1.5e-4).discretize(dt)  # the motor we actually drive

    # Np predicted samples (0.8 s), Nc moves, du_weight = R̄ on the voltage changes
    settings = mc.MPCSettings(Np=40, Nc=5, du_weight=0.02)
    limits = mc.InputConstraints(u_min=-6.0, u_max=6.0, du_min=-1.0, du_max=1.0)
    ctrl = mc.MPCController(nominal, settings, limits)  # Hildreth's QP procedure by default

    # Closed loop: 0 → 2 rad at t = 0, then back to 0.5 rad at t = 1.5 s
    sim = mc.Simulator(heavier, dt, x0=[0.0, 0.0])
    res = mc.run_closed_loop(ctrl, sim, lambda t: [2.0 if t < 1.5 else 0.5], steps=150)
    # a LinearModel carries names but no units: give them to the result for its repr and plot
    res = replace(res, output_units=("rad",), input_units=("V",), state_names=("angle", "speed"))

    print(res)  # a few summary lines
    m = mc.step_metrics(res.t[:75], res.y_true[:75, 0], 0.0, 2.0)
    print(f"first step 0 → 2 rad: overshoot {m.overshoot_pct:.1f} %, settling (±10 %) "
          f"{m.settling_time:.2f} s")
    print(f"final angle {res.y_true[-1, 0]:.4f} rad (set-point 0.5) despite the model error")
    print(f"voltage in [{res.u.min():.2f}, {res.u.max():.2f}] V, largest change "
          f"{np.abs(res.du).max():.2f} V per step, limit violations {res.limit_violations()}")

    out.mkdir(parents=True, exist_ok=True)
    fig = res.plot(title="DC motor angle, controller on the nominal model, heavier plant")
    fig.savefig(out / "closed_loop.png", dpi=110)
    res.to_frame().to_csv(out / "closed_loop.csv", index=False)  # one row per step
    print(f"wrote {out / 'closed_loop.png'} and {out / 'closed_loop.csv'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/examples/linear_mpc_own_model"))
    main(parser.parse_args().out)
