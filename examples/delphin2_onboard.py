"""The Delphin2 AUV's onboard depth controller, as it flew, on the nonlinear vehicle in the tank.

`mpc_casadi.delphin2` holds the reference case of the seed paper (Steenson et al.): the vehicle
model (CasADi), its parameters and the onboard tuning `ONBOARD` (4-state linear model, Np = 100,
Nc = 8, du_weight R̄ = 12·I, thrust 0.7–10 N, ±2 N per 0.1 s, limits on the first move only).
Here it dives the simulated vehicle (6 states, thruster lag, noisy depth and pitch sensors) from
the surface to 1 m, then to 2 m at 30 s. Before simulating, the unconstrained closed loop is
checked (linear model, python-control): its poles and input margins.

Run:  python examples/delphin2_onboard.py [--out DIR]
      (default results/examples/delphin2_onboard)
"""

import argparse
from pathlib import Path

import numpy as np

import mpc_casadi as mc
from mpc_casadi.delphin2 import ONBOARD, delphin2_controller, tank_simulator


def main(out: Path) -> None:
    """Run the example and write its files into ``out``."""
    ctrl = delphin2_controller(ONBOARD)  # Hildreth with the paper's settings, onboard fallback
    print(f"controller: Np={ctrl.settings.Np}, Nc={ctrl.settings.Nc}, "
          f"du_weight={ONBOARD.r:g}·I, backend {ctrl.backend_name}")

    loop = mc.unconstrained_loop(ctrl)  # the linear closed loop without constraints
    print(f"unconstrained loop: stable {loop.stable}, spectral radius "
          f"{loop.spectral_radius:.4f}")

    sim = tank_simulator(u0=ctrl.u)  # nonlinear plant at rest on the surface, seed 0 noise
    res = mc.run_closed_loop(ctrl, sim, lambda t: [1.0 if t < 30.0 else 2.0, 0.0], steps=600)
    print(res)

    first = res.t < 30.0
    m = mc.step_metrics(res.t[first], res.y_true[first, 0], 0.0, 1.0)
    print(f"0 → 1 m: overshoot {m.overshoot_pct:.1f} %, settling (±10 %) {m.settling_time:.1f} s")
    print(f"final depth {res.y_true[-1, 0]:.3f} m, final pitch "
          f"{np.rad2deg(res.y_true[-1, 1]):.2f}°, thrust limit violations {res.limit_violations()}")

    out.mkdir(parents=True, exist_ok=True)
    # pitch shown in degrees (the model's output is in rad)
    fig = res.plot(title="Delphin2 onboard MPC, tank test in simulation",
                   output_scale=(1.0, 180.0 / np.pi), output_units=("m", "deg"))
    fig.axes[0].invert_yaxis()  # depth grows downwards
    fig.savefig(out / "onboard_dive.png", dpi=110)
    res.to_frame().to_csv(out / "onboard_dive.csv", index=False)
    print(f"wrote {out / 'onboard_dive.png'} and {out / 'onboard_dive.csv'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/examples/delphin2_onboard"))
    main(parser.parse_args().out)
