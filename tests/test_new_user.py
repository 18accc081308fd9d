"""What a new user meets first: trim start, quiet solvers, typed errors on strings, short runs."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpc_casadi import Model
from mpc_casadi.closed_loop import run_closed_loop
from mpc_casadi.constraints import InputConstraints
from mpc_casadi.controller import MPCController
from mpc_casadi.settings import MPCSettings
from mpc_casadi.simulator import Simulator


def pendulum() -> Model:
    """A damped pendulum driven by a torque: ẍ = −2 sin x − 0.3 ẋ + u."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 0.3 * x[1] + u[0])
    return Model(x, u, rhs, x[0:1], name="pendulum")


# -- 1. from_casadi starts from the trim input --------------------------------------------------


@pytest.mark.parametrize("backend", ["hildreth", "osqp"])
def test_pendulum_held_at_trim_stays_there(backend):
    theta = 0.3
    x_op, u_op = np.array([theta, 0.0]), np.array([2.0 * np.sin(theta)])
    model = pendulum()
    ctrl = MPCController.from_casadi(
        model, x_op, u_op, 0.05,
        MPCSettings(Np=40, Nc=4, input_weight=0.1),
        InputConstraints(-1.5, 1.5, -0.2, 0.2),
        backend=backend,
    )
    np.testing.assert_allclose(ctrl.initial_input, u_op)
    res = run_closed_loop(ctrl, Simulator(model, 0.05, x_op, substeps=5), [theta], 200)
    assert np.max(np.abs(res.y_true[:, 0] - theta)) < 1e-6
    np.testing.assert_allclose(res.u[:, 0], u_op[0], atol=1e-6)


def test_trim_input_is_clipped_into_the_bounds_and_u0_still_wins():
    model = pendulum()
    settings = MPCSettings(Np=10, Nc=2)
    ctrl = MPCController.from_casadi(
        model, [0.3, 0.0], [2.0 * np.sin(0.3)], 0.05, settings, InputConstraints(-0.5, 0.5)
    )
    np.testing.assert_array_equal(ctrl.initial_input, [0.5])
    ctrl = MPCController.from_casadi(
        model, [0.3, 0.0], [0.59], 0.05, settings, InputConstraints(-1, 1), u0=[0.1]
    )
    np.testing.assert_array_equal(ctrl.initial_input, [0.1])
    ctrl = MPCController.from_casadi(model, [0.0, 0.0], [0.2], 0.05, settings)
    np.testing.assert_array_equal(ctrl.initial_input, [0.2])


# -- 7. text is not a number ------------------------------------------------------------------

TEXT_VALUES = [
    "0.5",
    b"0.5",
    np.array(["0.5"]),
    np.array(["0.5", 1.0], dtype=object),
    ["0.5", 1.0],
    [b"0.5"],
]


@pytest.mark.parametrize("value", TEXT_VALUES, ids=repr)
def test_text_is_rejected_by_make_step(value):
    from mpc_casadi.errors import ValidationError

    ctrl = MPCController.from_casadi(pendulum(), [0, 0], [0], 0.05, MPCSettings(Np=10, Nc=2))
    with pytest.raises(ValidationError, match="y must be numeric, got") as err:
        ctrl.make_step(y=value, r=[0.0])
    assert "0.5" in str(err.value)  # the bad value is named
    with pytest.raises(ValidationError, match="r must be numeric"):
        ctrl.make_step(y=[0.0], r=value)
    assert ctrl.counters.qp == 0  # nothing was solved on a string


@pytest.mark.parametrize("value", TEXT_VALUES, ids=repr)
def test_text_is_rejected_by_qp_problem_and_linear_model(value):
    from mpc_casadi.errors import ValidationError
    from mpc_casadi.linear import LinearModel
    from mpc_casadi.qp import QPProblem

    with pytest.raises(ValidationError, match="q must be numeric"):
        QPProblem(np.eye(np.size(value)), value)
    with pytest.raises(ValidationError, match="P must be numeric"):
        QPProblem(value, np.zeros(np.size(value)))
    with pytest.raises(ValidationError, match="A must be numeric"):
        LinearModel([value], np.ones((1, 1)), np.ones((1, 1)), 0.1)
    with pytest.raises(ValidationError, match="B must be numeric"):
        LinearModel(np.eye(1), value, np.ones((1, 1)), 0.1)


def test_numbers_still_convert():
    from mpc_casadi.validation import to_float_array

    np.testing.assert_array_equal(to_float_array([1, 2.5], "v"), [1.0, 2.5])
    np.testing.assert_array_equal(to_float_array(np.array([1.0], dtype=object), "v"), [1.0])
    np.testing.assert_array_equal(to_float_array(ca.DM([1, 2]), "v"), [[1.0], [2.0]])
    assert to_float_array(np.float32(2), "v") == 2.0


# -- 8. qpsolvers:daqp names an infeasible QP ---------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        {"G": np.array([[1.0, 0.0], [-1.0, 0.0]]), "h": np.array([-1.0, -1.0])},  # x1 ≤ −1, x1 ≥ 1
        {  # an equality outside the box, with a redundant inequality
            "G": np.array([[1.0, 0.0]]), "h": np.array([5.0]),
            "A": np.array([[1.0, 1.0]]), "b": np.array([3.0]),
            "lb": -np.ones(2), "ub": np.ones(2),
        },
    ],
    ids=["inequalities", "equality_and_box"],
)
def test_qpsolvers_daqp_reports_primal_infeasible(kw):
    from mpc_casadi.qp import QPProblem
    from mpc_casadi.solvers import available_backends, solve_qp
    from mpc_casadi.status import SolverStatus

    if "qpsolvers:daqp" not in available_backends():
        pytest.skip("qpsolvers:daqp not installed")
    sol = solve_qp(QPProblem(np.eye(2), np.ones(2), **kw), "qpsolvers:daqp")
    assert sol.status is SolverStatus.PRIMAL_INFEASIBLE
    assert sol.native_status == "exitflag -1"
    feasible = solve_qp(QPProblem(np.eye(2), np.ones(2), lb=-np.ones(2)), "qpsolvers:daqp")
    assert feasible.status is SolverStatus.SOLVED
