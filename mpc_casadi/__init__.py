"""mpc_casadi: build, cross-check and deploy model predictive controllers from CasADi models."""

from .errors import (
    BackendNotAvailableError,
    CodegenError,
    DimensionError,
    MpcCasadiError,
    SolverError,
    ValidationError,
)
from .linear import LinearModel
from .model import Model
from .qp import QPProblem, QPSolution, Residuals
from .status import SolverStatus

__all__ = [
    "BackendNotAvailableError",
    "CodegenError",
    "DimensionError",
    "LinearModel",
    "Model",
    "MpcCasadiError",
    "QPProblem",
    "QPSolution",
    "Residuals",
    "SolverError",
    "SolverStatus",
    "ValidationError",
]

__version__ = "0.1.0"
