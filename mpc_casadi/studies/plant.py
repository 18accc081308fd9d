"""The varied Delphin2 tank plant of a study case, with a compiled-friendly surface projection."""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.delphin2.model import delphin2_linear, delphin2_model
from mpc_casadi.delphin2.parameters import Delphin2Parameters
from mpc_casadi.delphin2.presets import CONTROL_PERIOD
from mpc_casadi.sim.simulator import SensorSettings, Simulator

PLANT_SCALES = {
    "buoyancy_scale": ("B",),
    "mass_scale": ("m", "M", "I"),
    "drag_scale": ("c_z", "c_theta"),
    "lag_scale": ("T_T",),
}
"""Study parameters that multiply Delphin2 fields: net buoyancy, mass (heave mass with added
mass, rigid mass in the restoring moment, pitch inertia), quadratic drags, thruster lag."""

PLANT_FIELDS = tuple(f.name for f in dataclasses.fields(Delphin2Parameters))


@lru_cache(maxsize=8)
def surface_projection_function(nx: int) -> ca.Function:
    """``casadi.Function`` form of :func:`~mpc_casadi.delphin2.model.surface_projection`.

    If Z < 0 then Z = 0 and Ż = max(Ż, 0); the same numbers as the NumPy version, but it can be
    built into a fused or compiled plant step.
    """
    x = ca.SX.sym("x", nx)
    above = x[0] < 0
    out = ca.vertcat(
        ca.if_else(above, 0.0, x[0]), ca.if_else(above, ca.fmax(x[1], 0.0), x[1]), x[2:]
    )
    return ca.Function("surface_projection", [x], [out], ["x"], ["x_projected"])


def plant_parameters(values: dict[str, Any], base: Delphin2Parameters | None = None) -> Any:
    """Delphin2 parameters of a case: ``base`` with the scales and ``plant.<field>`` values."""
    p = base or Delphin2Parameters()
    changes: dict[str, float] = {}
    for key, fields in PLANT_SCALES.items():
        if key in values:
            for f in fields:
                changes[f] = getattr(p, f) * float(values[key])
    for key, value in values.items():
        if key.startswith("plant."):
            changes[key[len("plant.") :]] = float(value)
    return p.with_changes(**changes) if changes else p


@lru_cache(maxsize=128)
def linearised_plant(params: Delphin2Parameters) -> LinearModel:
    """Discrete exact linearisation of the nonlinear vehicle (6 states, thruster lag) at hover.

    The quadratic drags have zero slope at rest, so this model has no damping: a pole test on
    it is conservative.
    """
    return delphin2_linear(params, variant="exact", thruster_lag=True).discretize(CONTROL_PERIOD)


def case_simulator(
    params: Delphin2Parameters,
    *,
    depth_noise: float,
    pitch_noise_deg: float,
    depth_offset: float,
    seed: int,
    u0: Any,
    plant_step: str = "fused",
) -> Simulator:
    """The tank simulator of :func:`~mpc_casadi.delphin2.presets.tank_simulator`, fused.

    Same model, initial state, sensors and sub-steps; the surface projection is the CasADi one
    so that the whole control period is one function call.
    """
    model = delphin2_model(params, thruster_lag=True)
    u0 = np.asarray(u0, dtype=float)
    x0 = np.array([0.0, 0.0, 0.0, 0.0, u0[0], u0[1]])
    sensors = SensorSettings(
        noise_std=[depth_noise, np.deg2rad(pitch_noise_deg)], offset=[depth_offset, 0.0], seed=seed
    )
    return Simulator(
        model,
        CONTROL_PERIOD,
        x0,
        substeps=10,
        projection=surface_projection_function(model.nx),
        sensors=sensors,
        plant_step=plant_step,
    )
