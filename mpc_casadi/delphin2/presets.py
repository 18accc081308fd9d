"""Delphin2 controller presets (the paper's and the onboard one) and the tank-test plant."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.delphin2.model import delphin2_linear, delphin2_model, surface_projection
from mpc_casadi.delphin2.parameters import Delphin2Parameters
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.sim.simulator import SensorSettings, Simulator

CONTROL_PERIOD = 0.1
"""Δt of the onboard controller (s)."""

ONBOARD_LIMITS = InputConstraints(
    u_min=[0.7, 0.7], u_max=[10.0, 10.0], du_min=[-2.0, -2.0], du_max=[2.0, 2.0]
)
"""Thrust limits that flew: 0.7 N ≤ T ≤ 10 N (only pushes down, never stops), |ΔT| ≤ 2 N/step."""


DEPTH_RANGE = (-1.0, 10.0)
"""Plausible depth readings and demands (m, positive down): 1 m above the surface (the paper's
transducer offset, waves) to 10 m — twice the 5 m test tank and over three times the deepest lake
mission (3 m) of the vehicle's documented operations."""
PITCH_MEASUREMENT_RANGE = (-np.pi / 2, np.pi / 2)
"""Plausible pitch readings (rad): ±90°, the whole range of an Euler pitch angle."""
PITCH_DEMAND_RANGE = (-np.deg2rad(45.0), np.deg2rad(45.0))
"""Plausible pitch demands (rad): ±45°, the onboard abort limit (a demand beyond it is garbage)."""

ONBOARD_FALLBACK = FallbackSettings(
    accept=("solved", "solved_inaccurate", "max_iter"),
    max_primal_residual=np.inf,
    max_innovation=[0.5, np.deg2rad(20.0)],
    output_min=[DEPTH_RANGE[0], PITCH_MEASUREMENT_RANGE[0]],
    output_max=[DEPTH_RANGE[1], PITCH_MEASUREMENT_RANGE[1]],
    setpoint_valid_min=[DEPTH_RANGE[0], PITCH_DEMAND_RANGE[0]],
    setpoint_valid_max=[DEPTH_RANGE[1], PITCH_DEMAND_RANGE[1]],
)
"""Use whatever Hildreth returns, then clip (as the vehicle did). Reject a depth reading more than
0.5 m or a pitch reading more than 20° from the prediction (measured in the robustness scenarios:
a 0.5 s, −2 m depth burst then moves the vehicle 1 cm instead of 0.8 m, with no false rejection in
the nominal, buoyancy and dropout runs). Readings and demands outside the vehicle's plausible
ranges (:data:`DEPTH_RANGE`, :data:`PITCH_MEASUREMENT_RANGE`, :data:`PITCH_DEMAND_RANGE`) are
treated like NaN, so a finite absurd word (1e300) never reaches the QP nor re-acquisition. For a
deployment also consider ``init_samples=3`` (a power-up glitch cannot become the estimate) and
``setpoint_max=[2.5, ...]`` (the onboard depth demand limit); both are generated in C too."""


@dataclass(frozen=True)
class Delphin2Tuning:
    """One Delphin2 controller configuration.

    ``thruster_lag`` selects the 6-state model of the paper (True) or the 4-state model that the
    onboard code used (False). ``constrained_moves=1`` is the onboard choice.
    """

    Np: int = 50
    Nc: int = 8
    r: float = 1.25
    thruster_lag: bool = True
    constrained_moves: int | None = 1
    linearisation: str = "paper"
    backend: str = "hildreth"
    output_weight: Any = 1.0

    def settings(self) -> MPCSettings:
        """The :class:`MPCSettings` of this tuning."""
        return MPCSettings(
            self.Np,
            self.Nc,
            du_weight=self.r,
            output_weight=self.output_weight,
            constrained_moves=self.constrained_moves,
        )


PAPER_FIG2 = Delphin2Tuning(Np=50, Nc=8, r=1.25, thruster_lag=True)
"""The tank test shown in the paper's Fig. 2 (Np = 50, R̄ = 1.25·I, 6-state model)."""

ONBOARD = Delphin2Tuning(Np=100, Nc=8, r=12.0, thruster_lag=False)
"""The controller as it flew: 4-state model, Np = 100, Nc = 8, R̄ = 12·I, first-move limits."""


def delphin2_controller(
    tuning: Delphin2Tuning = PAPER_FIG2,
    params: Delphin2Parameters | None = None,
    *,
    backend_settings: Any = None,
    constraints: InputConstraints = ONBOARD_LIMITS,
    u0: Any = None,
    **kwargs: Any,
) -> MPCController:
    """Build the Delphin2 depth–pitch MPC for a tuning.

    The Hildreth backend defaults to the paper's settings (30 iterations, Δλ² < 1e-7) and the
    fallback to the onboard behaviour (use whatever Hildreth returns, then clip to the limits).
    ``u0`` defaults to the lower thrust limit (the vehicle floating at the surface).
    """
    plant = delphin2_linear(
        params, variant=tuning.linearisation, thruster_lag=tuning.thruster_lag
    ).discretize(CONTROL_PERIOD)
    if backend_settings is None and tuning.backend == "hildreth":
        from mpc_casadi.qp.solvers.hildreth import HildrethSettings

        backend_settings = HildrethSettings.paper()
    kwargs.setdefault("fallback", ONBOARD_FALLBACK)
    return MPCController(
        plant,
        tuning.settings(),
        constraints,
        backend=tuning.backend,
        backend_settings=backend_settings,
        u0=constraints.u_min if u0 is None else u0,
        **kwargs,
    )


def tank_simulator(
    params: Delphin2Parameters | None = None,
    *,
    depth_noise: float = 0.01,
    pitch_noise_deg: float = 0.2,
    depth_offset: float = 0.0,
    seed: int | None = 0,
    u0: Any = (0.7, 0.7),
    plant_damping: bool = False,
    substeps: int = 10,
) -> Simulator:
    """The nonlinear vehicle (6 states, thruster lag) at rest on the surface, with noisy sensors.

    ``u0`` sets the initial actual thrust (the thrusters already turning at their minimum).
    """
    model = delphin2_model(params, thruster_lag=True, plant_damping=plant_damping)
    u0 = np.asarray(u0, dtype=float)
    x0 = np.array([0.0, 0.0, 0.0, 0.0, u0[0], u0[1]])
    sensors = SensorSettings(
        noise_std=[depth_noise, np.deg2rad(pitch_noise_deg)], offset=[depth_offset, 0.0], seed=seed
    )
    return Simulator(
        model, CONTROL_PERIOD, x0, substeps=substeps, projection=surface_projection, sensors=sensors
    )
