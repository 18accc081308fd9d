"""mpc_casadi: build, cross-check and deploy model predictive controllers from CasADi models."""

from typing import Any

from mpc_casadi.codegen.casadi_export import casadi_step
from mpc_casadi.core.constraints import InputConstraints, OutputConstraints, SoftOutputConstraints
from mpc_casadi.core.errors import (
    BackendNotAvailableError,
    CodegenError,
    ConcurrentUseError,
    DimensionError,
    MpcCasadiError,
    SolverError,
    ValidationError,
)
from mpc_casadi.core.linear_model import LinearModel, as_linear_model
from mpc_casadi.core.model import Model
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.version import __version__
from mpc_casadi.estimation.observer import AugmentedObserver
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.delay import with_input_delay
from mpc_casadi.linear.disturbance import split_inputs
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.problem import QPProblem, QPSolution, Residuals
from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.shell.records import StepRecord
from mpc_casadi.sim.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.sim.loop_analysis import LoopMargins, UnconstrainedLoop, unconstrained_loop
from mpc_casadi.sim.metrics import StepMetrics, step_metrics
from mpc_casadi.sim.simulator import SensorSettings, Simulator

__all__ = [
    "AugmentedObserver",
    "BackendNotAvailableError",
    "ClosedLoopResult",
    "CodegenError",
    "ConcurrentUseError",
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
    "__version__",
    "as_linear_model",
    "casadi_step",
    "run_closed_loop",
    "split_inputs",
    "step_metrics",
    "unconstrained_loop",
    "with_input_delay",
]



def study(*args: Any, **kwargs: Any) -> Any:
    """Run a parameter study: :func:`mpc_casadi.studies.run_study` (imported on first use)."""
    from mpc_casadi.studies import run_study

    return run_study(*args, **kwargs)
