"""Shared fixtures: one parametrised run per available QP backend, with per-backend tolerances."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends
from mpc_casadi.qp.solvers.qpsolvers_ import QpsolversSettings

#: ‖x − x_ref‖∞/(1 + ‖x_ref‖∞) accepted per backend on well-conditioned random QPs (default 1e-6).
X_TOL: dict[str, float] = {
    "proxqp": 1e-5,
    "qpsolvers:proxqp": 1e-5,
    "qpsolvers:clarabel": 1e-5,
    "qpsolvers:piqp": 1e-5,
    "qpsolvers:osqp": 1e-5,
    "casadi:proxqp": 1e-4,
    "casadi:highs": 1e-4,
    "casadi:osqp": 1e-4,
}

#: Residual tolerance (primal and dual) per backend on the 60-QP test set (default 1e-6).
RES_TOL: dict[str, float] = {"casadi:highs": 1e-5}


def settings_for(name: str) -> Any:
    """Settings used in the tests: defaults, except tight tolerances through qpsolvers."""
    if name == "qpsolvers:osqp":
        return QpsolversSettings(options={"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True})
    if name == "qpsolvers:proxqp":
        return QpsolversSettings(options={"eps_abs": 1e-9, "eps_rel": 0.0})
    return None


@pytest.fixture(params=available_backends())
def backend_name(request: pytest.FixtureRequest) -> str:
    """Every backend registered in this installation."""
    return request.param


def random_qp(
    seed: int, n: int = 6, *, ineq: bool = True, box: bool = True, eq: bool = True
) -> QPProblem:
    """A strictly convex QP whose optimum has active inequality and box constraints."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    P = M @ M.T + 0.5 * np.eye(n)
    q = 5.0 * rng.standard_normal(n)
    kw: dict[str, Any] = {}
    if ineq:
        kw["G"] = rng.standard_normal((3, n))
        kw["h"] = 0.1 * rng.random(3)
    if eq:
        kw["A"] = rng.standard_normal((1, n))
        kw["b"] = np.array([0.2])
    if box:
        kw["lb"] = -0.4 * np.ones(n)
        kw["ub"] = 0.5 * np.ones(n)
    return QPProblem(P, q, **kw)
