"""Delphin2: robust multi-stage NMPC over the buoyancy range of the robustness study.

The vehicle dives from the surface to 1 m with a depth limit of 1.05 m (at most 5 cm of
overshoot). The plant's net buoyancy is 2.5, 5 or 7.5 N up (the study's ±50 %); the nominal
NMPC plans with 5 N, the robust one with a scenario tree over {2.5, 5, 7.5} N (n_robust = 1).
Both are offset-free through the input-disturbance EKF. Toolkit only (no peer).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.model import Model
from mpc_casadi.delphin2.model import delphin2_model, surface_projection
from mpc_casadi.delphin2.parameters import Delphin2Parameters
from mpc_casadi.delphin2.presets import CONTROL_PERIOD, ONBOARD_LIMITS
from mpc_casadi.nmpc import NMPCController, NMPCSettings, PathConstraints, ScenarioTree
from mpc_casadi.sim.simulator import SensorSettings, Simulator

BUOYANCY = (-2.5, -5.0, -7.5)  # B [N], positive down: 2.5, 5 and 7.5 N up
DEPTH, LIMIT = 1.0, 1.05


def parametric_model() -> Model:
    """The nonlinear 6-state plant model with the net buoyancy B as a parameter."""
    base = Delphin2Parameters()
    m0 = delphin2_model(dataclasses.replace(base, B=0.0))
    b = ca.SX.sym("B")
    rhs = m0.rhs + ca.vertcat(0.0, b / base.M, 0.0, 0.0, 0.0, 0.0)
    return Model(m0.x, m0.u, rhs, m0.y, name="delphin2_B", p=b, p_nominal=[base.B],
                 state_names=m0.state_names, input_names=m0.input_names,
                 output_names=m0.output_names, parameter_names=("B",))


def controller(solver: str, robust: bool) -> NMPCController:
    """NMPC: Np = 25 intervals of 0.4 s (10 s), Nc = 8, Q = I, R̄ = 1.25·I, depth ≤ 1.05 m."""
    m = parametric_model()
    s = NMPCSettings(Np=25, dt=CONTROL_PERIOD, shooting_dt=0.4, Nc=8, output_weight=1.0,
                     du_weight=1.25, solver=solver, max_iter=10, tol=1e-6)
    tree = ScenarioTree({"B": list(BUOYANCY)}, n_robust=1) if robust else None
    u0 = ONBOARD_LIMITS.u_min
    return NMPCController(
        m, s, ONBOARD_LIMITS, x0=np.r_[0.0, 0.0, 0.0, 0.0, u0], u0=u0, estimator="input",
        path_constraints=PathConstraints(m.x[0], upper=LIMIT, soft=True, penalty=1e3),
        scenarios=tree, record=False,
    )


def closed_loop(ctrl: NMPCController, B: float, duration: float) -> dict[str, Any]:
    """The dive on the plant with buoyancy ``B``; depth error, peak depth and step times."""
    plant = delphin2_model(dataclasses.replace(Delphin2Parameters(), B=B))
    u0 = ONBOARD_LIMITS.u_min
    sim = Simulator(plant, CONTROL_PERIOD, np.r_[0.0, 0.0, 0.0, 0.0, u0], substeps=10,
                    projection=surface_projection,
                    sensors=SensorSettings(noise_std=[0.01, np.deg2rad(0.2)], seed=0))
    r = np.array([DEPTH, 0.0])
    depth, times = [], []
    for _ in range(round(duration / CONTROL_PERIOD)):
        y = sim.measure()
        t0 = time.process_time()
        u = ctrl.make_step(y, r)
        times.append(time.process_time() - t0)
        sim.advance(u)
        depth.append(sim.x[0])
    depth = np.array(depth)
    return {"rms": float(np.sqrt(np.mean((depth - DEPTH) ** 2))), "peak": float(depth.max()),
            "step_ms": 1e3 * np.array(times)}


def run(quick: bool) -> list[dict[str, Any]]:
    """Nominal and robust NMPC (RTI, SQP) at every buoyancy; rows in run.py's format."""
    duration = 40.0 if quick else 90.0
    solvers = ("rti",) if quick else ("rti", "sqp")
    rows = []
    for robust in (False, True):
        example = "delphin2_buoyancy_" + ("robust" if robust else "nominal")
        for solver in solvers:
            runs = [closed_loop(controller(solver, robust), B, duration) for B in BUOYANCY]
            rows.append({
                "example": example, "contender": f"toolkit-{solver}",
                "objective": float(np.mean([r["rms"] for r in runs])),
                "max_violation": float(max(max(r["peak"] for r in runs) - LIMIT, 0.0)),
                "step_ms_median": float(np.median(np.concatenate([r["step_ms"] for r in runs]))),
                "peak_depth_per_buoyancy": [round(r["peak"], 4) for r in runs],
                "rms_per_buoyancy": [round(r["rms"], 4) for r in runs],
            })
    return rows
