"""Estimation layer: the augmented-model observer, the disturbance EKF and the MHE."""

from mpc_casadi.estimation.ekf import DisturbanceEKF, StateFeedback
from mpc_casadi.estimation.mhe import MHEStepRecord, MovingHorizonEstimator
from mpc_casadi.estimation.mhe_settings import MHESettings
from mpc_casadi.estimation.observer import AugmentedObserver

__all__ = [
    "AugmentedObserver",
    "DisturbanceEKF",
    "MHESettings",
    "MHEStepRecord",
    "MovingHorizonEstimator",
    "StateFeedback",
]
