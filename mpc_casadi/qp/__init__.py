"""QP layer: problem and solution types, the backend protocol, certificates and the backends."""

from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPProblem, QPSolution, Residuals

__all__ = ["QPBackend", "QPProblem", "QPSolution", "Residuals"]
