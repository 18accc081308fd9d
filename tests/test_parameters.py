"""Model parameters: the Model, integrators, simulator, EKF, linearisation and the NMPC."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpc_casadi import InputConstraints, MPCSettings
from mpc_casadi.core.dynamics import AugmentedDynamics, DiscreteModel
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.core.parameters import parameter_preview, parameter_vector
from mpc_casadi.estimation.ekf import DisturbanceEKF
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.sim.simulator import Simulator


def tank(param: bool = True) -> Model:
    """A nonlinear tank: ẋ0 = −a √x0 + b u, ẋ1 = x0 − 0.5 x1; y = x1 (+ c)."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    if not param:
        rhs = ca.vertcat(-0.5 * ca.sqrt(x[0] + 1.0) + 0.8 * u[0], x[0] - 0.5 * x[1])
        return Model(x, u, rhs, x[1:2], name="tank")
    p = ca.SX.sym("p", 2)
    rhs = ca.vertcat(-p[0] * ca.sqrt(x[0] + 1.0) + p[1] * u[0], x[0] - 0.5 * x[1])
    return Model(x, u, rhs, x[1:2], name="tank", p=p, p_nominal=[0.5, 0.8],
                 parameter_names=("a", "b"))


def test_model_parameters_nominal_and_substitution():
    m = tank()
    assert m.n_p == 2 and m.parameter_names == ("a", "b")
    x, u = np.array([0.3, 0.2]), np.array([0.4])
    ref = tank(False)
    np.testing.assert_allclose(np.array(m.f(x, u)), np.array(ref.f(x, u)), atol=1e-15)
    np.testing.assert_allclose(np.array(m.f_p(x, u, [0.5, 0.8])), np.array(ref.f(x, u)))
    fixed = m.at_parameters([0.7, 1.0])
    assert fixed.n_p == 0
    np.testing.assert_allclose(np.array(fixed.f(x, u)), np.array(m.f_p(x, u, [0.7, 1.0])))
    lin = m.linearize(x, u, p=[0.7, 1.0])
    assert lin.B[0, 0] == pytest.approx(1.0)
    assert m.linearize(x, u).B[0, 0] == pytest.approx(0.8)
    xt, ut = m.trim([1.0, 2.0], [0.5], free_states=(0, 1), free_inputs=(), p=[0.5, 0.8])
    assert np.max(np.abs(np.array(m.f_p(xt, ut, [0.5, 0.8])))) < 1e-9
    assert ref.n_p == 0 and ref.p_nominal.shape == (0,)


def test_model_parameter_errors():
    x, u, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("p", 1)
    with pytest.raises(ValidationError, match="p_nominal"):
        Model(x, u, -p * x + u, x, p=p)
    with pytest.raises(DimensionError):
        Model(x, u, -p * x + u, x, p=p, p_nominal=[1.0, 2.0])
    with pytest.raises(ValidationError, match="NaN"):
        Model(x, u, -p * x + u, x, p=p, p_nominal=[np.nan])
    with pytest.raises(ValidationError, match="neither"):
        Model(x, u, -p * x + u, x)
    m = Model(x, u, -p * x + u, x, p=p, p_nominal=1.0)
    with pytest.raises(DimensionError):
        m.at_parameters([1.0, 2.0])
    with pytest.raises(ValidationError):
        m.linearize([0.0], [0.0], p=[np.inf])


def test_parameter_preview_shapes():
    np.testing.assert_array_equal(parameter_preview([1.0, 2.0], 2, 3), [[1, 2]] * 3)
    P = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(parameter_preview(P, 2, 3), P)
    np.testing.assert_array_equal(parameter_preview(P[:2], 2, 3), np.vstack([P[:2], P[1:2]]))
    with pytest.raises(DimensionError):
        parameter_preview(np.zeros((5, 2)), 2, 3)
    with pytest.raises(DimensionError):
        parameter_vector([1.0, 2.0, 3.0], 2)
    with pytest.raises(ValidationError):
        parameter_preview([[1.0, np.nan]] * 3, 2, 3)


def test_discrete_model_and_augmented_dynamics():
    m = tank()
    d = DiscreteModel.from_model(m, 0.1, substeps=2)
    assert d.n_p == 2
    x, u = np.array([0.3, 0.2]), np.array([0.4])
    d_ref = DiscreteModel.from_model(tank(False), 0.1, substeps=2)
    np.testing.assert_allclose(d.step(x, u), d_ref.step(x, u), atol=1e-15)
    assert not np.allclose(d.step(x, u, [0.9, 0.1]), d_ref.step(x, u))
    with pytest.raises(DimensionError):
        d.step(x, u, [1.0])
    for model in (m, d):
        dyn = AugmentedDynamics(model, "input")
        F = dyn.step_function(0.1, 2, parametric=True)
        Fn = dyn.step_function(0.1, 2)
        z = np.r_[x, 0.05]
        np.testing.assert_allclose(np.array(F(z, u, [0.5, 0.8])), np.array(Fn(z, u)),
                                   atol=1e-14)
    cv = AugmentedDynamics(m, "none").step_function(0.1, 1, "cvodes", parametric=True)
    rk = AugmentedDynamics(m, "none").step_function(0.1, 20, parametric=True)
    np.testing.assert_allclose(np.array(cv(x, u, [0.7, 1.0])), np.array(rk(x, u, [0.7, 1.0])),
                               atol=1e-6)


def test_simulator_runs_other_parameters():
    m = tank()
    sim_nom = Simulator(tank(False), 0.1, [0.3, 0.2])
    sim = Simulator(m, 0.1, [0.3, 0.2])
    np.testing.assert_allclose(sim.make_step([0.4]), sim_nom.make_step([0.4]), atol=1e-14)
    other = Simulator(m, 0.1, [0.3, 0.2], p=[0.9, 0.1])
    ref = Simulator(m.at_parameters([0.9, 0.1]), 0.1, [0.3, 0.2])
    np.testing.assert_allclose(other.make_step([0.4]), ref.make_step([0.4]), atol=1e-14)
    sim.set_parameters([0.9, 0.1])
    sim.reset()
    np.testing.assert_allclose(sim.make_step([0.4]), Simulator(
        m.at_parameters([0.9, 0.1]), 0.1, [0.3, 0.2]).make_step([0.4]), atol=1e-14)
    with pytest.raises(DimensionError):
        sim.set_parameters([1.0])
    with pytest.raises(ValidationError):
        Simulator(tank(False), 0.1, [0.3, 0.2], p=[1.0])


def test_ekf_parameter_aware():
    m = tank()
    ekf = DisturbanceEKF(m, 0.1, "output", x0=[0.3, 0.2])
    ref = DisturbanceEKF(m.at_parameters([0.9, 0.1]), 0.1, "output", x0=[0.3, 0.2])
    ekf.set_parameters([0.9, 0.1])
    for _ in range(3):
        np.testing.assert_allclose(ekf.correct(np.array([0.25])), ref.correct(np.array([0.25])),
                                   atol=1e-13)
        np.testing.assert_allclose(ekf.predict(np.array([0.4])), ref.predict(np.array([0.4])),
                                   atol=1e-13)
    with pytest.raises(ValidationError):
        ekf.set_parameters([np.nan, 1.0])


def test_linear_controller_linearised_at_parameters():
    m = tank()
    x_op, u_op = m.trim([1.0, 2.0], [0.5], free_states=(0, 1), free_inputs=(), p=[0.7, 1.0])
    s = MPCSettings(Np=10, Nc=3, output_weight=1.0, du_weight=0.1)
    a = MPCController.from_casadi(m, x_op, u_op, 0.1, s, p=[0.7, 1.0])
    b = MPCController.from_casadi(m.at_parameters([0.7, 1.0]), x_op, u_op, 0.1, s)
    np.testing.assert_allclose(a.plant.B, b.plant.B)


def _loop(ctrl, sim, steps, r, p_plan=None):
    us = []
    for k in range(steps):
        y = sim.measure() if k else sim.output()
        p = None if p_plan is None else p_plan(k)
        u = ctrl.make_step(y, r, p=p) if p is not None else ctrl.make_step(y, r)
        sim.advance(u)
        us.append(u)
    return np.array(us)


@pytest.mark.parametrize("solver", ["rti", "sqp", "ipopt"])
def test_nmpc_without_parameters_is_todays_controller(solver):
    """Anchor: a model with parameters at their nominal values = the model without them."""
    s = NMPCSettings(Np=8, dt=0.2, solver=solver, output_weight=2.0, du_weight=0.5)
    c = InputConstraints(u_min=0.0, u_max=1.0)
    runs = []
    for model in (tank(False), tank(True)):
        ctrl = NMPCController(model, s, c, x0=[0.3, 0.2])
        sim = Simulator(tank(False), 0.2, [0.3, 0.2])
        runs.append(_loop(ctrl, sim, 8, np.array([1.2])))
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-10, rtol=0)


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_nmpc_parameters_equal_substituted_model(solver):
    """A constant p: the NMPC equals the one on the model with p substituted."""
    s = NMPCSettings(Np=8, dt=0.2, solver=solver, output_weight=2.0, du_weight=0.5)
    pv = [0.9, 1.2]
    a = NMPCController(tank(), s, x0=[0.3, 0.2], p=pv)
    b = NMPCController(tank().at_parameters(pv), s, x0=[0.3, 0.2])
    ua = _loop(a, Simulator(tank(), 0.2, [0.3, 0.2], p=pv), 6, np.array([1.0]))
    ub = _loop(b, Simulator(tank(), 0.2, [0.3, 0.2], p=pv), 6, np.array([1.0]))
    np.testing.assert_allclose(ua, ub, atol=1e-8)


def test_nmpc_parameter_preview_and_errors():
    s = NMPCSettings(Np=6, dt=0.2, solver="sqp", output_weight=2.0, du_weight=0.5)
    ctrl = NMPCController(tank(), s, x0=[0.3, 0.2])
    # a preview in which b drops at node 3: the plan must differ from the constant-b plan
    P = np.tile([0.5, 0.8], (7, 1))
    P[3:, 1] = 0.2
    _, U1 = ctrl.solve_ocp([0.3, 0.2, 0.0], [1.0])
    ctrl.set_parameters(P)
    np.testing.assert_array_equal(ctrl.parameters, P)
    Z2, U2 = ctrl.solve_ocp([0.3, 0.2, 0.0], [1.0])
    assert np.max(np.abs(U1 - U2)) > 1e-3
    # the trajectory is consistent with the preview (defects ~ 0 at the solution)
    for i in range(6):
        zf = ctrl.ocp.propagate(Z2[i], U2[i], P[i])
        np.testing.assert_allclose(zf, Z2[i + 1], atol=1e-6)
    with pytest.raises(DimensionError):
        ctrl.set_parameters(np.zeros((4, 2)))
    with pytest.raises(DimensionError):
        ctrl.make_step([0.2], [1.0], p=[1.0, 2.0, 3.0])
    with pytest.raises(ValidationError):
        ctrl.make_step([0.2], [1.0], p=[np.nan, 1.0])
    with pytest.raises(DimensionError):
        NMPCController(tank(), s, x0=[0.3, 0.2], p=[1.0])
