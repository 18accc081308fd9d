"""Nonlinear MPC on CasADi models: multiple shooting, RTI/SQP/IPOPT, offset-free EKF."""

from mpc_casadi.core.dynamics import AugmentedDynamics, DiscreteModel
from mpc_casadi.core.scaling import Scaling
from mpc_casadi.estimation.ekf import DisturbanceEKF, StateFeedback
from mpc_casadi.nmpc.controller import (
    NMPC_BACKENDS,
    NMPCController,
    NMPCStepRecord,
    default_nmpc_backend,
)
from mpc_casadi.nmpc.costs import NonlinearLeastSquares, StageCost, TerminalCost
from mpc_casadi.nmpc.general import GeneralOCP
from mpc_casadi.nmpc.hessian import HessianSettings
from mpc_casadi.nmpc.multistage import ScenarioTree
from mpc_casadi.nmpc.nlp import IpoptOCP, NLPResult
from mpc_casadi.nmpc.nonlinear_constraints import PathConstraints, TerminalConstraints
from mpc_casadi.nmpc.settings import NMPCSettings
from mpc_casadi.nmpc.transcription import MultipleShootingOCP, StateBounds, SubQP

__all__ = [
    "NMPC_BACKENDS",
    "AugmentedDynamics",
    "DiscreteModel",
    "DisturbanceEKF",
    "GeneralOCP",
    "HessianSettings",
    "IpoptOCP",
    "MultipleShootingOCP",
    "NLPResult",
    "NMPCController",
    "NMPCSettings",
    "NMPCStepRecord",
    "NonlinearLeastSquares",
    "PathConstraints",
    "Scaling",
    "ScenarioTree",
    "StageCost",
    "StateBounds",
    "StateFeedback",
    "SubQP",
    "TerminalConstraints",
    "TerminalCost",
    "default_nmpc_backend",
]
