"""Estimation layer: the augmented-model observer and the disturbance EKF."""

from mpc_casadi.estimation.ekf import DisturbanceEKF, StateFeedback
from mpc_casadi.estimation.observer import AugmentedObserver

__all__ = ["AugmentedObserver", "DisturbanceEKF", "StateFeedback"]
