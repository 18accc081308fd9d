"""Nonlinear MPC on CasADi models: multiple shooting, RTI/SQP/IPOPT, offset-free EKF."""

from mpc_casadi.core.dynamics import AugmentedDynamics, DiscreteModel
from mpc_casadi.estimation.ekf import DisturbanceEKF, StateFeedback
from mpc_casadi.nmpc.controller import (
    NMPC_BACKENDS,
    NMPCController,
    NMPCStepRecord,
    default_nmpc_backend,
)
from mpc_casadi.nmpc.nlp import IpoptOCP, NLPResult
from mpc_casadi.nmpc.settings import NMPCSettings
from mpc_casadi.nmpc.transcription import MultipleShootingOCP, StateBounds, SubQP

__all__ = [
    "NMPC_BACKENDS",
    "AugmentedDynamics",
    "DiscreteModel",
    "DisturbanceEKF",
    "IpoptOCP",
    "MultipleShootingOCP",
    "NLPResult",
    "NMPCController",
    "NMPCSettings",
    "NMPCStepRecord",
    "StateBounds",
    "StateFeedback",
    "SubQP",
    "default_nmpc_backend",
]
