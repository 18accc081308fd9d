"""Example case factory that is not Delphin2: a cart on a hardening spring, linear MPC or NMPC."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.model import Model
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.sim.simulator import SensorSettings, Simulator
from mpc_casadi.studies.factory import CaseFactory, CaseSetup

DT = 0.05
"""Control period (s)."""

NOMINAL = {"mass": 1.0, "stiffness": 2.0, "hardening": 4.0, "damping": 0.4}
"""Cart mass (kg), linear spring (N/m), cubic spring (N/m³) and viscous damping (N·s/m)."""

LIMITS = InputConstraints(u_min=-3.0, u_max=3.0, du_min=-0.5, du_max=0.5)
"""Force limits (N) and force rate limits (N per period)."""


def cart_model(mass: float, stiffness: float, hardening: float, damping: float) -> Model:
    """ẍ = (F − k x − k₃ x³ − c ẋ) / m; output the position x."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    acc = (u[0] - stiffness * x[0] - hardening * x[0] ** 3 - damping * x[1]) / mass
    return Model(
        x, u, ca.vertcat(x[1], acc), x[0], name="cart",
        state_names=("position", "velocity"), input_names=("force",),
        output_names=("position",), state_units=("m", "m/s"), input_units=("N",),
        output_units=("m",),
    )


def _controller(p: dict[str, Any]) -> Any:
    model = cart_model(**NOMINAL)  # the controller always uses the nominal cart
    if p["controller"] == "nmpc":
        from mpc_casadi.nmpc import NMPCController, NMPCSettings

        settings = NMPCSettings(
            Np=int(p["Np"]), dt=DT, Nc=int(p["Nc"]), output_weight=float(p["output_weight"]),
            du_weight=float(p["du_weight"]),
        )
        return NMPCController(model, settings, constraints=LIMITS, x0=np.zeros(2))
    if p["controller"] != "linear":
        raise ValueError(f"controller must be 'linear' or 'nmpc', got {p['controller']!r}")
    plant = model.linearize(np.zeros(2), np.zeros(1)).discretize(DT)
    settings = MPCSettings(
        int(p["Np"]), int(p["Nc"]), du_weight=float(p["du_weight"]),
        output_weight=float(p["output_weight"]),
    )
    return MPCController(plant, settings, LIMITS)


def build_cart_case(params: dict[str, Any]) -> CaseSetup:
    """The controller (nominal model) and the varied cart simulator of one case."""
    p = CART.defaults | params
    plant = cart_model(
        NOMINAL["mass"] * float(p["mass_scale"]), float(p["stiffness"]),
        float(p["hardening"]), NOMINAL["damping"] * float(p["damping_scale"]),
    )
    sensors = SensorSettings(noise_std=float(p["noise"]), seed=int(p.get("case_seed", 0)))
    sim = Simulator(plant, DT, np.zeros(2), substeps=4, sensors=sensors)
    return CaseSetup(_controller(p), sim)


CART = CaseFactory(
    build=build_cart_case,
    dt=DT,
    parameters={
        "controller": str, "Np": int, "Nc": int, "du_weight": float, "output_weight": float,
        "mass_scale": float, "stiffness": float, "hardening": float, "damping_scale": float,
        "noise": float,
    },
    defaults={
        "controller": "linear", "Np": 40, "Nc": 5, "du_weight": 1.0, "output_weight": 1.0,
        "mass_scale": 1.0, "stiffness": NOMINAL["stiffness"], "hardening": NOMINAL["hardening"],
        "damping_scale": 1.0, "noise": 0.002,
    },
    controller_parameters=("controller", "Np", "Nc", "du_weight", "output_weight"),
    outputs=("position [m]",),
    track=0,
    name="cart on a hardening spring",
)
"""``factory = "mpc_casadi.studies.examples.cart:CART"``: position steps of a cart on a
hardening spring; linear MPC (Hildreth, compilable) or NMPC (RTI) on the nominal cart, the plant
varied in mass, stiffness, hardening and damping."""
