"""mpc_casadi: build, cross-check and deploy model predictive controllers from CasADi models."""

from .closed_loop import ClosedLoopResult, run_closed_loop
from .constraints import InputConstraints, OutputConstraints, SoftOutputConstraints
from .controller import FallbackSettings, MPCController, StepRecord
from .delay import with_input_delay
from .disturbance import split_inputs
from .errors import (
    BackendNotAvailableError,
    CodegenError,
    DimensionError,
    MpcCasadiError,
    SolverError,
    ValidationError,
)
from .linear import LinearModel
from .metrics import StepMetrics, step_metrics
from .model import Model
from .observer import AugmentedObserver
from .qp import QPProblem, QPSolution, Residuals
from .settings import MPCSettings
from .simulator import SensorSettings, Simulator
from .status import SolverStatus

__all__ = [
    "AugmentedObserver",
    "BackendNotAvailableError",
    "ClosedLoopResult",
    "CodegenError",
    "DimensionError",
    "FallbackSettings",
    "InputConstraints",
    "LinearModel",
    "MPCController",
    "MPCSettings",
    "Model",
    "MpcCasadiError",
    "OutputConstraints",
    "QPProblem",
    "QPSolution",
    "Residuals",
    "SensorSettings",
    "Simulator",
    "SoftOutputConstraints",
    "SolverError",
    "SolverStatus",
    "StepMetrics",
    "StepRecord",
    "ValidationError",
    "run_closed_loop",
    "split_inputs",
    "step_metrics",
    "with_input_delay",
]

__version__ = "0.1.0"
