"""Vehicle models: the Delphin2 AUV depth/pitch model, its parameters, trim and linearisations."""

from .delphin2 import (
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
from .delphin2_mpc import (
    ONBOARD,
    ONBOARD_LIMITS,
    PAPER_FIG2,
    Delphin2Tuning,
    delphin2_controller,
    tank_simulator,
)
from .delphin2_parameters import Delphin2Parameters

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
