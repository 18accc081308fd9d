"""Simulation and analysis: simulator, closed loop, metrics, plots, loop analysis and comparison."""

from mpc_casadi.sim.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.sim.metrics import StepMetrics, step_metrics
from mpc_casadi.sim.simulator import SensorSettings, Simulator

__all__ = [
    "ClosedLoopResult",
    "SensorSettings",
    "Simulator",
    "StepMetrics",
    "run_closed_loop",
    "step_metrics",
]
