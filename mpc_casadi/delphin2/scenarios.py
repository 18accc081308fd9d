"""Delphin2 closed-loop scenarios for backend cross-validation and benchmarks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from mpc_casadi.delphin2.model import delphin2_model
from mpc_casadi.delphin2.parameters import Delphin2Parameters
from mpc_casadi.delphin2.presets import Delphin2Tuning, delphin2_controller, tank_simulator
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.qp.crossval import BackendSpec
from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.sim.loop_compare import Scenario
from mpc_casadi.sim.simulator import Simulator

AGGRESSIVE = Delphin2Tuning(Np=50, Nc=8, r=0.2, thruster_lag=True, constrained_moves=None)
"""A tuning that drives the thrusters into their amplitude and rate limits on all Nc moves."""


def controller_for(spec: BackendSpec, tuning: Delphin2Tuning = AGGRESSIVE) -> MPCController:
    """The Delphin2 controller with a given backend and its settings (default: the backend's own).

    Uses the library's default fallback (accept only checked solutions), not the onboard one.
    """
    from mpc_casadi.qp.solvers import get_backend

    settings = (
        spec.settings if spec.settings is not None else get_backend(spec.name).settings_type()
    )
    return delphin2_controller(
        replace(tuning, backend=spec.name), backend_settings=settings, fallback=FallbackSettings()
    )


def constrained_dive(
    params: Delphin2Parameters | None = None,
    *,
    depth: float = 2.5,
    duration: float = 60.0,
    buoyancy_change_at: float = 30.0,
    buoyancy_factor: float = 1.5,
    tuning: Delphin2Tuning = AGGRESSIVE,
    seed: int = 0,
) -> Scenario:
    """Aggressive tuning, a large depth step and a buoyancy change: constraints really active.

    The step goes from the surface to ``depth`` (default 2.5 m, the onboard depth limit); the net
    buoyancy is multiplied by ``buoyancy_factor`` at ``buoyancy_change_at`` seconds.
    """
    p = params or Delphin2Parameters()
    changed = delphin2_model(p.with_changes(B=p.B * buoyancy_factor), thruster_lag=True)

    def buoyancy_event(sim: Simulator) -> None:
        sim.replace_model(changed)

    def make_sim() -> Simulator:
        return tank_simulator(p, seed=seed)

    return Scenario(
        name=(
            f"dive 0→{depth:g} m, Np={tuning.Np}, r={tuning.r:g}, all-move limits, "
            f"buoyancy ×{buoyancy_factor:g} at {buoyancy_change_at:g} s"
        ),
        make_controller=lambda spec: controller_for(spec, tuning),
        make_simulator=make_sim,
        setpoint=np.array([depth, 0.0]),
        steps=round(duration / 0.1),
        events=((buoyancy_change_at, buoyancy_event),),
    )
