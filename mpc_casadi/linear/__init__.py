"""Linear MPC: Wang's augmented model, prediction, condensed/sparse formulations, the controller."""

from mpc_casadi.core.linear_model import LinearModel, as_linear_model
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings

__all__ = ["LinearModel", "MPCController", "MPCSettings", "as_linear_model"]
