"""The Delphin2 AUV reference case: model, parameters, onboard presets, scenarios, studies."""

from mpc_casadi.delphin2.model import (
    LINEAR_VARIANTS,
    cos_approximation_error,
    delphin2_controller_model,
    delphin2_linear,
    delphin2_model,
    hover_trim,
    max_thrust,
    rpm_to_thrust,
    surface_projection,
    thrust_to_rpm,
)
from mpc_casadi.delphin2.parameters import Delphin2Parameters
from mpc_casadi.delphin2.presets import (
    ONBOARD,
    ONBOARD_LIMITS,
    PAPER_FIG2,
    Delphin2Tuning,
    delphin2_controller,
    tank_simulator,
)

__all__ = [
    "LINEAR_VARIANTS",
    "ONBOARD",
    "ONBOARD_LIMITS",
    "PAPER_FIG2",
    "Delphin2Parameters",
    "Delphin2Tuning",
    "cos_approximation_error",
    "delphin2_controller",
    "delphin2_controller_model",
    "delphin2_linear",
    "delphin2_model",
    "hover_trim",
    "max_thrust",
    "rpm_to_thrust",
    "surface_projection",
    "tank_simulator",
    "thrust_to_rpm",
]
