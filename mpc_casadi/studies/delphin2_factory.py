"""The Delphin2 tank test as case factories: the linear presets and the nonlinear MPC."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_casadi.delphin2.presets import CONTROL_PERIOD, ONBOARD_LIMITS
from mpc_casadi.studies.factory import CaseFactory, CaseSetup
from mpc_casadi.studies.plant import case_simulator, plant_parameters
from mpc_casadi.studies.runner import _simulate, _tuning_key, build_controller, result_columns
from mpc_casadi.studies.spec import DEFAULTS, PARAMETERS, PLANT_PARAMETERS, PRESETS


def _reference(row: np.ndarray) -> np.ndarray:
    """A Delphin2 set-point row ``[depth_m, pitch_deg]`` as the controller's ``r`` (rad)."""
    return np.array([row[0], np.deg2rad(row[1])])


def _simulator(p: Mapping[str, Any], u0: Any) -> Any:
    return case_simulator(
        plant_parameters(dict(p)),
        depth_noise=float(p["depth_noise"]),
        pitch_noise_deg=float(p["pitch_noise_deg"]),
        depth_offset=float(p["depth_offset"]),
        seed=int(p.get("case_seed", 0)),
        u0=u0,
        plant_step=str(p.get("plant_step", "fused")),
    )


@dataclass
class Delphin2TankFactory:
    """The Delphin2 tank test with the linear MPC presets (what ``Study()`` runs by default).

    ``build`` gives the case's controller (:func:`~mpc_casadi.studies.runner.build_controller`)
    and tank simulator; ``run`` is the study's Delphin2 closed loop with its full metrics
    (:data:`~mpc_casadi.studies.runner.SEGMENT_METRICS`, ``CASE_METRICS``).
    """

    preset: str = "onboard"
    dt: float = CONTROL_PERIOD
    parameters: Mapping[str, type] = field(default_factory=lambda: dict(PARAMETERS))
    name: str = "delphin2 tank test"
    outputs: tuple[str, ...] = ("depth [m]", "pitch [rad]")
    track: int = 0

    @property
    def defaults(self) -> dict[str, Any]:
        """The study defaults with the preset's tuning."""
        return DEFAULTS | PRESETS[self.preset]

    def kind(self, key: str) -> type:
        """Declared type of parameter ``key``."""
        from mpc_casadi.studies.factory import FactorySpecError

        if key not in self.parameters:
            raise FactorySpecError(f"unknown parameter {key!r} (known: {sorted(self.parameters)})")
        return self.parameters[key]

    def controller_key(self, params: Mapping[str, Any]) -> tuple[Any, ...]:
        """The tuning part of the parameters."""
        return _tuning_key(params)

    def metric_columns(self, n_segments: int) -> dict[str, str]:
        """The Delphin2 metric columns."""
        return result_columns(n_segments)

    def build(self, params: Mapping[str, Any]) -> CaseSetup:
        """Controller and tank simulator of a case."""
        p = self.defaults | dict(params)
        ctrl = build_controller(p)
        return CaseSetup(ctrl, _simulator(p, ctrl.u), _reference)

    def run(self, params: dict[str, Any], settings: Mapping[str, Any], seed: int) -> dict:
        """The study's Delphin2 closed loop."""
        s = dict(settings)
        s.setdefault("plant_step", "fused")
        s.setdefault("setpoints", [])
        return _simulate(self.defaults | params, s, seed)


DELPHIN2_FACTORY = Delphin2TankFactory()
"""The default factory of a study: the Delphin2 tank test with the onboard preset."""

NMPC_PARAMETERS: dict[str, type] = {
    "Np": int,
    "Nc": int,
    "q_depth": float,
    "q_pitch": float,
    "r": float,
    "input_weight": float,
    "estimator": str,
    "ekf_qd": float,
    "solver": str,
    "constrained_moves": int,
    "depth_noise": float,
    "pitch_noise_deg": float,
    "depth_offset": float,
    "seed": int,
} | PLANT_PARAMETERS
"""Parameters of :func:`delphin2_nmpc_case`: horizons, output weights on depth and pitch,
move weight ``r`` (R̄ = r·I), ``input_weight`` on u − u_hover, the EKF's disturbance model
(``"input"``/``"output"``) and its disturbance process noise ``ekf_qd`` (variance per
period; larger learns a model error faster), the solver (``"rti"``/``"sqp"``), limits on the first
``constrained_moves`` moves (0: all), sensors and the plant variations of the linear study."""

NMPC_DEFAULTS: dict[str, Any] = {
    "Np": 50,
    "Nc": 8,
    "q_depth": 1.0,
    "q_pitch": 1.0,
    "r": 1.25,
    "input_weight": 0.0,
    "estimator": "input",
    "ekf_qd": 1e-4,
    "solver": "rti",
    "constrained_moves": 0,
    "depth_noise": 0.01,
    "pitch_noise_deg": 0.2,
    "depth_offset": 0.0,
    "seed": 0,
}
"""The NMPC of the NMPC experiment (Np = 50 at dt = 0.1 s, Nc = 8, Q = I, R̄ = 1.25·I)."""


def _build_nmpc(p: dict[str, Any]) -> CaseSetup:
    from mpc_casadi.delphin2.model import delphin2_model, hover_trim
    from mpc_casadi.nmpc import NMPCController, NMPCSettings

    p = NMPC_DEFAULTS | p
    model = delphin2_model(None, thruster_lag=True)
    u0 = np.asarray(ONBOARD_LIMITS.u_min, dtype=float)
    x0 = np.r_[0.0, 0.0, 0.0, 0.0, u0]
    cm = int(p["constrained_moves"])
    input_ref = 0.0
    if float(p["input_weight"]) > 0:
        input_ref = np.asarray(hover_trim(None)[1], dtype=float).reshape(-1)
    settings = NMPCSettings(
        Np=int(p["Np"]),
        dt=CONTROL_PERIOD,
        Nc=int(p["Nc"]),
        output_weight=[float(p["q_depth"]), float(p["q_pitch"])],
        du_weight=float(p["r"]),
        input_weight=float(p["input_weight"]),
        input_ref=input_ref,
        solver=str(p["solver"]),
        constrained_moves=None if cm == 0 else cm,
    )
    from mpc_casadi.estimation.ekf import DisturbanceEKF

    kind = str(p["estimator"])
    nd = 2  # a force on each thruster (input) or an offset on each output: 2 either way
    ekf = DisturbanceEKF(
        model, CONTROL_PERIOD, kind, Q=np.r_[np.full(model.nx, 1e-6), np.full(nd, p["ekf_qd"])],
        x0=x0, substeps=settings.substeps, integrator=settings.integrator,
    )
    ctrl = NMPCController(model, settings, constraints=ONBOARD_LIMITS, x0=x0, u0=u0,
                          estimator=ekf)
    return CaseSetup(ctrl, _simulator(p, u0), _reference)


delphin2_nmpc_case = CaseFactory(
    build=_build_nmpc,
    dt=CONTROL_PERIOD,
    parameters=NMPC_PARAMETERS,
    defaults=NMPC_DEFAULTS,
    controller_parameters=None,
    outputs=("depth [m]", "pitch [rad]"),
    track=0,
    name="delphin2 NMPC tank test",
)
"""The Delphin2 tank test with the nonlinear MPC (RTI on the full 6-state model, nominal
parameters, offset-free EKF) and the study's plant; ``factory =
"mpc_casadi.studies.delphin2_factory:delphin2_nmpc_case"``."""
