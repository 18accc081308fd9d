"""Nonlinear MPC on CasADi models: multiple shooting, RTI/SQP/IPOPT, offset-free EKF."""

from .controller import NMPC_BACKENDS, NMPCController, NMPCStepRecord, default_nmpc_backend
from .dynamics import AugmentedDynamics, DiscreteModel
from .estimator import DisturbanceEKF, StateFeedback
from .nlp import IpoptOCP, NLPResult
from .settings import NMPCSettings
from .transcription import MultipleShootingOCP, StateBounds, SubQP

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
