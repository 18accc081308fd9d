"""Nonlinear MPC with an EKF on a nonlinear plant: the level of two tanks in cascade.

A pump fills tank 1 (q [L/s], 0–1.5 L/s, ±0.1 L/s per 2 s step), which drains through an
orifice into tank 2, which drains out (Torricelli: outflow a·√(2 g h)). The controlled output is
the level h2 of tank 2 [m], measured with 2 mm noise.

The NMPC (real-time iteration, multiple shooting, one QP per step) predicts with the nominal
model; the simulated plant's outlet of tank 2 is 20 % larger and, at 300 s, a leak opens that
drains tank 1 further. Two estimators run the same NMPC:

- an EKF with an *input disturbance* state (d is added to the pump flow): it learns the model
  error, so the level reaches its set-point without offset;
- a plain EKF of the two levels (no disturbance state): the model error leaves an offset.

Run:  python examples/nmpc_ekf_two_tanks.py [--out DIR]
      (default results/examples/nmpc_ekf_two_tanks)
"""

import argparse
from pathlib import Path

import casadi as ca
import numpy as np

import mpc_casadi as mc
from mpc_casadi.estimation import DisturbanceEKF
from mpc_casadi.nmpc import NMPCController, NMPCSettings

G = 9.81  # m/s²
AREA = 0.05  # tank cross-section [m²]


def two_tanks(outlet2=2.0e-4, leak=0.0, outlet1=2.0e-4):
    """CasADi model of the cascade; orifice areas [m²], ``leak`` an extra orifice of tank 1."""
    x = ca.SX.sym("h", 2)  # levels [m]
    u = ca.SX.sym("q", 1)  # pump flow [L/s]
    h1, h2 = ca.fmax(x[0], 0.0), ca.fmax(x[1], 0.0)
    q12 = outlet1 * ca.sqrt(2 * G * h1)
    rhs = ca.vertcat(
        (1e-3 * u[0] - q12 - leak * ca.sqrt(2 * G * h1)) / AREA,
        (q12 - outlet2 * ca.sqrt(2 * G * h2)) / AREA,
    )
    return mc.Model(x, u, rhs, y=x[1], name="two_tanks",
                    state_names=("h1", "h2"), input_names=("pump",), output_names=("h2",),
                    state_units=("m", "m"), input_units=("L/s",), output_units=("m",))


def run(estimator_kind: str, steps: int = 300) -> mc.ClosedLoopResult:
    """One closed loop with the EKF ``estimator_kind`` ("input" or "none")."""
    dt = 2.0
    nominal = two_tanks()
    x0 = [0.3, 0.3]
    u0 = 1e3 * 2.0e-4 * np.sqrt(2 * G * 0.3)  # the flow that holds 0.3 m (nominal)
    ekf = DisturbanceEKF(nominal, dt, estimator_kind, R=[0.002**2], x0=x0, substeps=4)
    settings = NMPCSettings(Np=40, dt=dt, Nc=10, output_weight=100.0, du_weight=1.0,
                            solver="rti", substeps=4)
    limits = mc.InputConstraints(u_min=0.0, u_max=1.5, du_min=-0.1, du_max=0.1)
    nmpc = NMPCController(nominal, settings, limits, x0=x0, u0=[u0], estimator=ekf)
    plant = mc.Simulator(two_tanks(outlet2=2.4e-4), dt, x0=x0, substeps=8,
                         sensors=mc.SensorSettings(noise_std=0.002, seed=1))
    leak = (300.0, lambda sim: sim.replace_model(two_tanks(outlet2=2.4e-4, leak=0.3e-4)))
    return mc.run_closed_loop(nmpc, plant, lambda t: [0.5 if t < 150.0 else 0.4], steps,
                              events=[leak])


def main(out: Path) -> None:
    """Run the example and write its files into ``out``."""
    runs = {kind: run(kind) for kind in ("input", "none")}
    for kind, res in runs.items():
        tail = res.t >= res.t[-1] - 60.0  # the last minute
        offset = float(np.mean(res.y_true[tail, 0] - res.r[tail, 0]))
        print(f"EKF {kind!r:8}: mean offset over the last 60 s {1e3 * offset:+.1f} mm, "
              f"limit violations {res.limit_violations()}, sources {set(res.sources)}")
    print(runs["input"])

    out.mkdir(parents=True, exist_ok=True)
    res = runs["input"]
    fig = res.plot(title="two tanks: NMPC (RTI) + input-disturbance EKF; leak opens at 300 s")
    ax = fig.axes[0]  # add the run without a disturbance state, for comparison
    ax.plot(runs["none"].t, runs["none"].y_true[:, 0], lw=1.0, label="true, EKF without d")
    ax.legend(fontsize=7)
    fig.savefig(out / "two_tanks.png", dpi=110)
    frame = res.to_frame()
    frame = frame.assign(y_true_h2_no_disturbance_state=runs["none"].y_true[:, 0])
    frame.to_csv(out / "two_tanks.csv", index=False)
    print(f"wrote {out / 'two_tanks.png'} and {out / 'two_tanks.csv'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/examples/nmpc_ekf_two_tanks"))
    main(parser.parse_args().out)
