import casadi as ca
import numpy as np
import pytest

from mpc_casadi import Model
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller, tank_simulator
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.sim.closed_loop import run_closed_loop
from mpc_casadi.sim.metrics import step_metrics
from mpc_casadi.sim.simulator import Simulator


@pytest.mark.parametrize("tuning", [PAPER_FIG2, ONBOARD], ids=["paper_fig2", "onboard"])
def test_delphin2_reaches_one_metre_within_limits(tuning):
    ctrl = delphin2_controller(tuning)
    sim = tank_simulator(seed=1, u0=ctrl.u)
    res = run_closed_loop(ctrl, sim, [1.0, 0.0], 600)
    m = step_metrics(res.t, res.y_true[:, 0], 0.0, 1.0)
    assert m.stable
    assert abs(m.final_value - 1.0) < 0.03
    assert abs(np.rad2deg(res.y_true[-1, 1])) < 2.0
    assert res.limit_violations() == 0
    assert np.all(res.u >= 0.7 - 1e-12) and np.all(res.u <= 10 + 1e-12)
    assert np.all(np.abs(res.du) <= 2 + 1e-12)
    if tuning is PAPER_FIG2:  # this tuning saturates the thrust: the constraints matter here
        assert np.any(res.iterations > 0) and np.any(np.isclose(res.u, 0.7))


def test_depth_never_above_surface_and_noise_is_repeatable():
    a = run_closed_loop(delphin2_controller(PAPER_FIG2), tank_simulator(seed=5), [1.0, 0.0], 100)
    b = run_closed_loop(delphin2_controller(PAPER_FIG2), tank_simulator(seed=5), [1.0, 0.0], 100)
    c = run_closed_loop(delphin2_controller(PAPER_FIG2), tank_simulator(seed=6), [1.0, 0.0], 100)
    assert np.all(a.x_plant[:, 0] >= 0.0)
    np.testing.assert_array_equal(a.u, b.u)
    assert not np.array_equal(a.y_meas, c.y_meas)


def test_depth_offset_shifts_the_measured_depth():
    ctrl = delphin2_controller(ONBOARD)
    res = run_closed_loop(ctrl, tank_simulator(depth_offset=0.1, depth_noise=0.0), [1.0, 0.0], 600)
    # offset-free tracking of the *measured* depth: the true depth ends 0.1 m short
    assert res.y_meas[-1, 0] == pytest.approx(1.0, abs=0.02)
    assert res.y_true[-1, 0] == pytest.approx(0.9, abs=0.02)


def test_generic_casadi_model_to_running_controller():
    """Any CasADi model: a damped pendulum on a cart-like input, linearised at the origin."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 0.3 * x[1] + u[0])
    model = Model(x, u, rhs, x[0:1], name="pendulum")
    ctrl = MPCController.from_casadi(
        model,
        [0, 0],
        [0],
        0.05,
        MPCSettings(Np=40, Nc=4, du_weight=0.1),
        InputConstraints(-1.5, 1.5, -0.2, 0.2),
        backend="osqp",
    )
    sim = Simulator(model, 0.05, [0.0, 0.0], substeps=5)
    res = run_closed_loop(ctrl, sim, [0.5], 400)
    assert res.y_true[-1, 0] == pytest.approx(0.5, abs=1e-3)
    assert res.limit_violations() == 0
    assert np.max(np.abs(res.du)) == pytest.approx(0.2)  # the rate limit was reached
