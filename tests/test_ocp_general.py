"""The general OCP: NLS and general costs, nonlinear constraints, scaling, scenario trees."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpc_casadi import InputConstraints
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.nmpc import (
    HessianSettings,
    NMPCController,
    NMPCSettings,
    NonlinearLeastSquares,
    PathConstraints,
    Scaling,
    ScenarioTree,
    StageCost,
    TerminalConstraints,
    TerminalCost,
)
from mpc_casadi.nmpc.hessian import convexify
from mpc_casadi.sim.simulator import Simulator


def tank(scale: float = 1.0) -> Model:
    """ẋ0 = −a √(x0 + 1) + b u, ẋ1 = x0 − 0.5 x1, y = x1; states (and u) multiplied by scale."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    p = ca.SX.sym("p", 2)
    xs, us = x / scale, u / scale
    rhs = scale * ca.vertcat(-p[0] * ca.sqrt(xs[0] + 1.0) + p[1] * us[0], xs[0] - 0.5 * xs[1])
    return Model(x, u, rhs, x[1:2], name="tank", p=p, p_nominal=[0.5, 0.8],
                 parameter_names=("a", "b"))


X0 = np.array([0.3, 0.2])
LIMITS = InputConstraints(u_min=0.0, u_max=1.0, du_min=-0.3, du_max=0.3)
BOUNDS = ([-1.0, -1.0], [5.0, 1.05])


def run(ctrl, steps=8, r=1.2, plant_p=None):
    sim = Simulator(tank(), 0.2, X0, p=plant_p)
    us = []
    for _ in range(steps):
        u = ctrl.make_step(sim.output(), np.array([r]))
        sim.advance(u)
        us.append(u)
    return np.array(us), sim


def settings(solver, form="condensed", **kw):
    base = dict(Np=8, dt=0.2, solver=solver, output_weight=2.0, du_weight=0.5, formulation=form,
                state_weight=0.1, input_weight=0.05, terminal_weight=3.0, input_ref=0.2)
    base.update(kw)
    return NMPCSettings(**base)


@pytest.mark.parametrize("solver,form", [("rti", "condensed"), ("sqp", "condensed"),
                                         ("sqp", "sparse"), ("ipopt", "condensed")])
def test_general_path_and_nls_equal_tracking(solver, form):
    """Anchors: the general OCP with unit scaling, and NLS with diagonal weights, = today's."""
    m = tank()
    s = settings(solver, form)
    nls = [NonlinearLeastSquares(m.y, 2.0, m.y, 5.0, reference="setpoint"),
           NonlinearLeastSquares(ca.vertcat(m.x, m.u), [0.1, 0.1, 0.05], m.x, 0.1,
                                 reference=[0, 0, 0.2], terminal_reference=[0, 0])]
    runs = []
    for kw in ({}, {"scaling": Scaling()}, {"scaling": Scaling(x=[2.0, 3.0], u=0.5)},
               {"cost": nls}):
        ctrl = NMPCController(m, s, LIMITS, x0=X0, estimator="input", state_bounds=BOUNDS, **kw)
        assert (ctrl.general is None) == (not kw)
        runs.append(run(ctrl)[0])
        assert ctrl.counters.statuses == {"solved": 8}
    tol = 1e-8 if solver == "ipopt" else 1e-10
    for other in runs[1:]:
        np.testing.assert_allclose(other, runs[0], atol=tol, rtol=0)


def test_nls_full_weight_matrix():
    """A full weight matrix W = LᵀL equals the diagonal NLS of the rotated residual L ρ."""
    m = tank()
    L = np.array([[1.0, 0.5], [0.0, 0.8]])
    W = L.T @ L
    s = settings("sqp", du_weight=0.5)
    res = ca.vertcat(m.x[1] - 1.0, m.u[0] - 0.2)
    a = NMPCController(m, s, LIMITS, x0=X0, estimator="state",
                       cost=NonlinearLeastSquares(res, W))
    b = NMPCController(m, s, LIMITS, x0=X0, estimator="state",
                       cost=NonlinearLeastSquares(ca.mtimes(ca.DM(L), res), 1.0))
    _, Ua = a.solve_ocp(X0, [0.0])
    _, Ub = b.solve_ocp(X0, [0.0])
    np.testing.assert_allclose(Ua, Ub, atol=1e-9)
    with pytest.raises(ValidationError):
        NonlinearLeastSquares(res, [[1.0, 2.0], [2.0, 1.0]])  # not PSD
    with pytest.raises(DimensionError):
        NonlinearLeastSquares(res, np.eye(3))
    with pytest.raises(ValidationError):
        NonlinearLeastSquares(res, [np.nan, 1.0])


def economic(m):
    x, u = m.x, m.u
    return [StageCost(-x[1] + 0.5 * (u[0] - 0.3) ** 2 + 0.2 * ca.sin(3 * x[0])),
            TerminalCost(-2 * x[1])]


@pytest.mark.parametrize("form", ["condensed", "sparse"])
@pytest.mark.parametrize("kind", ["exact", "gauss_newton"])
def test_exact_sqp_converges_to_ipopt(form, kind):
    """Anchor: SQP (convexified Hessian) at convergence = IPOPT on a nonconvex economic OCP."""
    m = tank()
    path = PathConstraints(m.x[0] ** 2 + 0.5 * m.u[0], upper=1.0)
    out = {}
    for solver in ("ipopt", "sqp"):
        s = NMPCSettings(Np=10, dt=0.2, solver=solver, du_weight=0.1, formulation=form,
                         max_iter=100, tol=1e-10)
        ctrl = NMPCController(m, s, InputConstraints(u_min=0.0, u_max=1.0), x0=X0,
                              estimator="state", cost=economic(m), path_constraints=path,
                              hessian=HessianSettings(kind), state_bounds=([-1, -1], [5, 1.0]))
        out[solver] = ctrl.solve_ocp(X0, [0.0])[1]
        assert ctrl.last_info["converged"]
        if solver == "sqp" and form == "condensed" and kind == "exact":
            assert ctrl.last_info["qps"] <= 12  # Newton-type convergence
    np.testing.assert_allclose(out["sqp"], out["ipopt"], atol=1e-6)


def test_nonconvex_hessian_convexified_or_honest():
    H = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    for mode in ("clip", "shift"):
        Hc, changed = convexify(H, HessianSettings("exact", mode))
        assert changed == 2 and np.linalg.eigvalsh(Hc).min() >= -1e-12
    Hc, changed = convexify(np.diag([1.0, 2.0]), HessianSettings("exact"))
    assert changed == 0 and np.array_equal(Hc, np.diag([1.0, 2.0]))
    # "none": the QP layer refuses the nonconvex QP, the controller falls back honestly
    m = tank()
    cost = [StageCost(-(m.x[0] - 0.3) ** 2 - (m.u[0] - 0.5) ** 2)]
    s = NMPCSettings(Np=5, dt=0.2, solver="rti", du_weight=0.0, formulation="sparse")
    ctrl = NMPCController(m, s, InputConstraints(u_min=0.0, u_max=1.0), x0=X0,
                          estimator="state", cost=cost,
                          hessian=HessianSettings("exact", "none"))
    u = ctrl.make_step(X0, [0.0])
    assert ctrl.log[-1].status is SolverStatus.NONCONVEX and ctrl.log[-1].source == "hold"
    assert 0.0 <= u[0] <= 1.0
    ok = NMPCController(m, s, InputConstraints(u_min=0.0, u_max=1.0), x0=X0,
                        estimator="state", cost=cost, hessian=HessianSettings("exact"))
    ok.make_step(X0, [0.0])
    assert ok.log[-1].source == "qp"


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_path_and_terminal_constraints(solver):
    m = tank()
    s = settings(solver)
    lim = 0.4
    path = PathConstraints(m.x[1], upper=lim)  # state-only: nodes 1 … N
    ctrl = NMPCController(m, s, LIMITS, x0=X0, estimator="state", path_constraints=path)
    Z, _ = ctrl.solve_ocp(X0, [1.2])
    assert Z[1:, 1].max() <= lim + 1e-7
    assert Z[1:, 1].max() >= lim - 1e-3  # active: the set-point is beyond it
    term = TerminalConstraints(m.x[1], lower=0.3, upper=0.32)
    ctrl = NMPCController(m, s, LIMITS, x0=X0, estimator="state", terminal_constraints=term)
    Z, _ = ctrl.solve_ocp(X0, [1.2])
    assert 0.3 - 1e-7 <= Z[-1, 1] <= 0.32 + 1e-7
    # mixed input-state row at every interval
    mixed = PathConstraints(m.x[0] + m.u[0], upper=1.0)
    ctrl = NMPCController(m, s, LIMITS, x0=X0, estimator="state", path_constraints=mixed)
    Z, U = ctrl.solve_ocp(X0, [1.2])
    assert np.max(Z[:-1, 0] + U[:, 0]) <= 1.0 + 1e-7


def test_infeasible_hard_constraint_is_honest_and_soft_holds():
    m = tank()
    s = settings("sqp")
    bad = PathConstraints(m.x[1], upper=-5.0)  # unreachable within the horizon
    ctrl = NMPCController(m, s, LIMITS, x0=X0, estimator="state", path_constraints=bad)
    u = ctrl.make_step(X0, [1.2])
    rec = ctrl.log[-1]
    assert rec.source == "hold" and rec.status is not SolverStatus.SOLVED
    assert LIMITS.u_min[0] <= u[0] <= LIMITS.u_max[0]
    soft = PathConstraints(m.x[1], upper=0.5, soft=True, penalty=50.0)
    ctrl = NMPCController(m, s, LIMITS, x0=[0.3, 0.8], estimator="state", path_constraints=soft)
    ctrl.solve_ocp([0.3, 0.8], [1.2])  # starts above 0.5: the slack absorbs it
    assert ctrl.last_info["converged"]
    hard = PathConstraints(m.x[1], upper=0.5)
    with pytest.raises(ValidationError):
        NMPCController(m, s, LIMITS, x0=X0, estimator="state",
                       path_constraints=PathConstraints(m.x[1], lower=1.0, upper=0.0))
    with pytest.raises(ValidationError):
        NMPCController(m, s, LIMITS, x0=X0, estimator="state", path_constraints=[hard, 3])


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_scaling_badly_scaled_problem(solver):
    """States and inputs ×1e4: with scaling the plan is the unscaled problem's plan ×1e4."""
    k = 1e4
    s = NMPCSettings(Np=8, dt=0.2, solver=solver, output_weight=2.0, du_weight=0.5,
                     max_iter=50)
    ref = NMPCController(tank(), s, LIMITS, x0=X0, estimator="state", state_bounds=BOUNDS)
    _, U_ref = ref.solve_ocp(X0, [1.2])
    big_limits = InputConstraints(u_min=0.0, u_max=k, du_min=-0.3 * k, du_max=0.3 * k)
    s_big = NMPCSettings(Np=8, dt=0.2, solver=solver, output_weight=2.0 / k**2,
                         du_weight=0.5 / k**2, max_iter=50)
    for sc in (Scaling(x=k, u=k), "auto"):
        big = NMPCController(tank(k), s_big, big_limits, x0=X0 * k, estimator="state",
                             state_bounds=(np.array(BOUNDS[0]) * k, np.array(BOUNDS[1]) * k),
                             scaling=sc)
        _, U_big = big.solve_ocp(X0 * k, [1.2 * k])
        np.testing.assert_allclose(U_big / k, U_ref, atol=1e-6)
    with pytest.raises(ValidationError):
        Scaling(x=[1.0, -1.0])
    with pytest.raises(DimensionError):
        NMPCController(tank(), s, x0=X0, scaling=Scaling(x=[1.0, 2.0, 3.0]))


@pytest.mark.parametrize("solver", ["rti", "sqp", "ipopt"])
def test_one_scenario_tree_is_nominal(solver):
    m = tank()
    s = settings(solver)
    a = NMPCController(m, s, LIMITS, x0=X0, estimator="input", state_bounds=BOUNDS)
    b = NMPCController(m, s, LIMITS, x0=X0, estimator="input", state_bounds=BOUNDS,
                       scenarios=ScenarioTree({"a": [0.5]}, n_robust=1))
    tol = 1e-8 if solver == "ipopt" else 1e-10
    np.testing.assert_allclose(run(b)[0], run(a)[0], atol=tol, rtol=0)


@pytest.mark.parametrize("form", ["condensed", "sparse"])
def test_multistage_nonanticipative_and_sqp_equals_ipopt(form):
    m = tank()
    tree = ScenarioTree({"a": [0.4, 0.6], "b": [0.7, 0.9]}, n_robust=2)
    assert tree.n_scenarios == 16
    out = {}
    for solver in ("ipopt", "sqp"):
        s = settings(solver, form, max_iter=50, tol=1e-10)
        ctrl = NMPCController(m, s, InputConstraints(u_min=0.0, u_max=1.0), x0=X0,
                              estimator="state", state_bounds=BOUNDS, scenarios=tree,
                              path_constraints=PathConstraints(m.x[1], upper=0.3))
        ctrl.solve_ocp(X0, [1.2])
        g = ctrl.general
        assert g.nK == 1 + 4 + 16 * (8 - 2)
        plans = [g.decode(g.w, X0, si) for si in range(g.S)]
        U = np.array([p[1] for p in plans])
        assert np.ptp(U[:, 0]) == 0.0  # first move common
        assert np.ptp(U[:4, 1]) == 0.0 and np.ptp(U[:, 1]) > 1e-6  # branch after stage 0
        assert np.ptp(U[:, 2]) > 1e-6
        assert max(p[0][1:, 1].max() for p in plans) <= 0.3 + 1e-7  # every scenario holds it
        out[solver] = U
    np.testing.assert_allclose(out["sqp"], out["ipopt"], atol=1e-6)
    with pytest.raises(ValidationError):
        NMPCController(m, settings("sqp"), x0=X0, scenarios=ScenarioTree({"c": [1.0]}))
    with pytest.raises(DimensionError):
        ScenarioTree({"a": [0.4, 0.6]}, weights=[1.0, 2.0, 3.0])


def test_robust_holds_constraint_where_nominal_does_not():
    """The plant's gain b differs from the nominal one: only the robust plan keeps x1 ≤ 0.7."""
    m = tank()
    s = settings("sqp", output_weight=20.0, du_weight=0.05, max_iter=30)
    path = PathConstraints(m.x[1], upper=0.7)
    worst = None
    for robust in (False, True):
        tree = ScenarioTree({"b": [0.8, 1.3]}, n_robust=1) if robust else None
        ctrl = NMPCController(m, s, InputConstraints(u_min=0.0, u_max=1.0), x0=X0,
                              estimator="state", path_constraints=path, scenarios=tree)
        sim = Simulator(m, 0.2, X0, p=[0.5, 1.3])
        peak = 0.0
        for _ in range(25):
            u = ctrl.make_step(sim.x, [1.0])
            sim.advance(u)
            peak = max(peak, sim.x[1])
        if not robust:
            worst = peak
        else:
            assert peak <= 0.7 + 1e-3 < worst


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_general_path_keeps_soft_output_constraints(solver):
    from mpc_casadi import SoftOutputConstraints

    soft = SoftOutputConstraints(y_min=[-np.inf], y_max=[0.5], penalty=5.0)
    runs = [run(NMPCController(tank(), settings(solver), LIMITS, x0=X0, estimator="input",
                               output_constraints=soft, **kw), steps=12)[0]
            for kw in ({}, {"scaling": Scaling()})]
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-9, rtol=0)
