"""mpc_casadi: build, cross-check and deploy model predictive controllers from CasADi models."""

from typing import Any

from .casadi_export import casadi_step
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
from .linear import LinearModel, as_linear_model
from .loop_analysis import LoopMargins, UnconstrainedLoop, unconstrained_loop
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
    "LoopMargins",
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
    "UnconstrainedLoop",
    "ValidationError",
    "as_linear_model",
    "casadi_step",
    "run_closed_loop",
    "split_inputs",
    "step_metrics",
    "unconstrained_loop",
    "with_input_delay",
]

__version__ = "0.1.0"


def study(*args: Any, **kwargs: Any) -> Any:
    """Run a parameter study: :func:`mpc_casadi.studies.run_study` (imported on first use)."""
    from .studies import run_study

    return run_study(*args, **kwargs)
