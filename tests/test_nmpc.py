"""Nonlinear MPC on Delphin2: SQP = IPOPT, AD = finite differences, EKF, offset-free, QP hooks."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_casadi import (
    DimensionError,
    FallbackSettings,
    InputConstraints,
    QPProblem,
    SoftOutputConstraints,
    ValidationError,
    run_closed_loop,
)
from mpc_casadi.core.dynamics import AugmentedDynamics, with_jacobians
from mpc_casadi.delphin2 import ONBOARD_LIMITS, Delphin2Parameters, delphin2_model, tank_simulator
from mpc_casadi.nmpc import DisturbanceEKF, NMPCController, NMPCSettings
from mpc_casadi.qp.crossval import run_crossval
from mpc_casadi.sim.simulator import Simulator

DT = 0.1
X_REST = np.array([0.0, 0.0, 0.0, 0.0, 0.7, 0.7])
U_REST = np.array([0.7, 0.7])


@pytest.fixture(scope="module")
def plant():
    return delphin2_model()


def _settings(**kw) -> NMPCSettings:
    base = {"Np": 20, "dt": DT, "Nc": 5, "output_weight": [20.0, 50.0], "du_weight": 1.0}
    base.update(kw)
    return NMPCSettings(**base)


def _random_states(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Random states inside the envelope, inputs inside the limits, set-points."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        x = np.array([
            rng.uniform(0.0, 3.0), rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4),
            rng.uniform(-0.2, 0.2), *rng.uniform(0.7, 6.0, 2),
        ])
        u = rng.uniform(0.7, 6.0, 2)
        r = np.array([rng.uniform(0.0, 3.0), rng.uniform(-0.2, 0.2)])
        out.append((x, u, r))
    return out


def test_sqp_converges_to_ipopt(plant):
    """Converged Gauss–Newton SQP and IPOPT solve the same NLP: same decision variables."""
    states = _random_states(50, seed=7)
    kw = {"Np": 10, "Nc": 4, "output_weight": [2000.0, 5000.0], "du_weight": 0.1}
    sqp = NMPCController(plant, _settings(solver="sqp", tol=1e-11, max_iter=60, **kw),
                         ONBOARD_LIMITS, backend="qpsolvers:daqp", x0=X_REST,
                         estimator="state", record=False)
    ipopt = NMPCController(plant, _settings(solver="ipopt", tol=1e-12, **kw), ONBOARD_LIMITS,
                           x0=X_REST, estimator="state", record=False)
    worst, active = 0.0, 0
    for x, u, r in states:
        Zs, Us = sqp.solve_ocp(x, r, u)
        assert sqp.last_info["converged"]
        Zi, Ui = ipopt.solve_ocp(x, r, u)
        err = max(np.abs(Us - Ui).max(), np.abs(Zs - Zi).max())
        worst = max(worst, err)
        dU = np.diff(np.vstack([u, Us]), axis=0)
        active += int(np.any(np.isclose(Us, 0.7, atol=1e-7) | np.isclose(Us, 10.0, atol=1e-7)
                             | np.isclose(np.abs(dU), 2.0, atol=1e-7)))
    assert worst <= 1e-8, worst  # measured 4.6e-10
    assert active >= 10  # thrust amplitude or rate limits are active at many of the states


def test_jacobians_match_finite_differences(plant):
    dyn = AugmentedDynamics(plant, "input")
    jac = with_jacobians(dyn.step_function(0.2, 2))
    rng = np.random.default_rng(0)
    for _ in range(5):
        z = np.r_[rng.uniform(-0.5, 0.5, 4), rng.uniform(1, 5, 2), rng.uniform(-0.5, 0.5, 2)]
        u = rng.uniform(1, 5, 2)
        _f0, A, B = (np.asarray(v) for v in jac(z, u))
        h = 1e-6
        A_fd = np.column_stack([
            (np.asarray(jac(z + h * e, u)[0]) - np.asarray(jac(z - h * e, u)[0])).ravel() / (2 * h)
            for e in np.eye(z.size)
        ])
        B_fd = np.column_stack([
            (np.asarray(jac(z, u + h * e)[0]) - np.asarray(jac(z, u - h * e)[0])).ravel() / (2 * h)
            for e in np.eye(u.size)
        ])
        np.testing.assert_allclose(A, A_fd, atol=1e-7)
        np.testing.assert_allclose(B, B_fd, atol=1e-7)
    C = np.asarray(dyn.output_jac(z)[1])
    np.testing.assert_allclose(C[:, :6], [[1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0]])


def test_condensed_and_sparse_give_the_same_step(plant):
    """The same RTI subproblem in both forms, on every step of a nonlinear run."""
    ctrls = {
        form: NMPCController(plant, _settings(formulation=form), ONBOARD_LIMITS,
                             backend="qpsolvers:daqp" if form == "condensed" else "qpsolvers:piqp",
                             x0=X_REST, u0=U_REST)
        for form in ("condensed", "sparse")
    }
    runs = {form: run_closed_loop(c, tank_simulator(), [1.0, 0.0], 25) for form, c in ctrls.items()}
    np.testing.assert_allclose(runs["sparse"].u, runs["condensed"].u, atol=1e-5)
    assert set(runs["sparse"].sources) == {"qp"}


def test_ekf_converges_on_the_nonlinear_model_with_noise(plant):
    sim = Simulator(plant, DT, [1.0, 0.0, 0.1, 0.0, 3.0, 2.0], substeps=5,
                    sensors=__import__("mpc_casadi").SensorSettings(noise_std=[0.01, 0.0035]))
    ekf = DisturbanceEKF(plant, DT, "input", R=np.diag([1e-4, 1.2e-5]),
                         x0=[0.5, 0.0, 0.0, 0.0, 2.5, 2.5], substeps=5)
    u = np.array([3.0, 2.0])
    errs = []
    y = sim.measure()
    for _ in range(300):
        errs.append(np.abs(ekf.predicted_output() - plant.output(sim.x)))
        ekf.correct(y)
        ekf.predict(u)
        y = sim.make_step(u)
    errs = np.array(errs)
    assert errs[:5].max() > 0.1  # it started wrong
    assert errs[-100:, 0].mean() < 0.01 and errs[-100:, 1].mean() < 0.005
    assert np.abs(ekf.d_hat).max() < 0.05  # no model error: no disturbance


def test_offset_free_under_a_buoyancy_error():
    """The controller's model has the nominal buoyancy; the plant has lost 1 N: zero offset.

    The default estimator picks an input disturbance (the output kind is not detectable on the
    depth integrator).
    """
    kind = None
    model = delphin2_model()
    plant = delphin2_model(Delphin2Parameters(B=-4.0))
    ctrl = NMPCController(model, _settings(Np=20, Nc=4, output_weight=[300.0, 300.0]),
                          ONBOARD_LIMITS, backend="qpsolvers:daqp", x0=X_REST, u0=U_REST,
                          estimator=kind)
    sim = Simulator(plant, DT, X_REST, substeps=2)
    r = np.array([1.0, 0.0])
    assert ctrl.estimator.kind == "input"
    res = run_closed_loop(ctrl, sim, r, 700)
    final = res.y_true[-20:]
    assert np.abs(final - r).max() < 1e-3, np.abs(final - r).max()
    assert res.limit_violations() == 0
    # the disturbance estimate explains the error (output kind: a steady offset in y)
    assert np.abs(ctrl.d_hat).max() > 1e-3


def test_state_feedback_without_disturbance_model_has_an_offset():
    """The anchor of the previous test: without the disturbance state the offset stays."""
    model = delphin2_model()
    plant = delphin2_model(Delphin2Parameters(B=-4.0))
    ctrl = NMPCController(model, _settings(Np=20, Nc=4), ONBOARD_LIMITS, backend="qpsolvers:daqp",
                          x0=X_REST, u0=U_REST, estimator="state", record=False)
    sim = Simulator(plant, DT, X_REST, substeps=2)
    for _ in range(400):
        ctrl.make_step(sim.x.copy(), [1.0, 0.0])
        sim.make_step(ctrl.u)
    assert abs(plant.output(sim.x)[0] - 1.0) > 5e-3


def test_recorded_subproblems_cross_validate(plant):
    ctrl = NMPCController(plant, _settings(Np=15), ONBOARD_LIMITS, backend="qpsolvers:daqp",
                          x0=X_REST, u0=U_REST)
    run_closed_loop(ctrl, tank_simulator(), [1.0, 0.0], 6)
    problems = ctrl.solved_problems()
    assert len(problems) == 6 and ctrl.last_problem is problems[-1]
    res = run_crossval(problems, ["hildreth", "qpsolvers:quadprog", "osqp"],
                       reference="qpsolvers:daqp")
    for s in res.summaries:
        assert s.agree == 6, s


def test_recorded_subproblems_are_bounded_in_memory(plant, monkeypatch):
    """The kept QPs are the newest that fit in QP_LOG_BYTES (at least one), oldest dropped."""
    import mpc_casadi.nmpc.controller as nc

    ctrl = NMPCController(plant, _settings(Np=15), ONBOARD_LIMITS, backend="qpsolvers:daqp",
                          x0=X_REST, u0=U_REST)
    run_closed_loop(ctrl, tank_simulator(), [1.0, 0.0], 3)
    one = nc._problem_bytes(ctrl.last_problem)
    assert one > 0
    monkeypatch.setattr(nc, "QP_LOG_BYTES", int(2.5 * one))
    run_closed_loop(ctrl, tank_simulator(), [1.0, 0.0], 5)
    kept = ctrl.solved_problems()
    assert len(kept) == 2 and kept[-1] is ctrl.last_problem
    assert ctrl._problem_bytes == sum(nc._problem_bytes(p) for p in kept)
    monkeypatch.setattr(nc, "QP_LOG_BYTES", 1)
    run_closed_loop(ctrl, tank_simulator(), [1.0, 0.0], 2)
    assert ctrl.solved_problems() == [ctrl.last_problem]


def test_rti_phases_are_timed_and_limits_hold(plant):
    ctrl = NMPCController(plant, _settings(), ONBOARD_LIMITS, backend="hildreth", x0=X_REST,
                          u0=U_REST)
    sim = tank_simulator()
    y = sim.measure()
    rng = np.random.default_rng(1)
    for _ in range(40):
        ctrl.prepare()
        assert ctrl.prepared
        u_prev = ctrl.u
        u = ctrl.feedback(y, [rng.uniform(0, 3), rng.uniform(-0.3, 0.3)])
        c = ctrl.constraints
        assert np.all(u >= c.u_min - 1e-12) and np.all(u <= c.u_max + 1e-12)
        assert np.all(np.abs(u - u_prev) <= c.du_max + 1e-12)
        y = sim.make_step(u)
    rec = ctrl.log[-1]
    assert rec.prep_time > 0 and rec.feedback_time > 0 and rec.sqp_iterations == 1
    assert ctrl.counters.qp == 40


def test_fallback_shifts_the_plan_then_holds(plant):
    ctrl = NMPCController(plant, _settings(), ONBOARD_LIMITS, backend="qpsolvers:daqp",
                          x0=X_REST, u0=U_REST, fallback=FallbackSettings(accept=()))
    for _ in range(3):
        u = ctrl.make_step([0.0, 0.0], [1.0, 0.0])
        np.testing.assert_array_equal(u, U_REST)  # nothing accepted, no plan: hold
    assert ctrl.counters.hold == 3
    ok = NMPCController(plant, _settings(), ONBOARD_LIMITS, backend="qpsolvers:daqp",
                        x0=X_REST, u0=U_REST)
    ok.make_step([0.0, 0.0], [1.0, 0.0])
    ok.fallback = FallbackSettings(accept=())
    ok.make_step([0.0, 0.0], [1.0, 0.0])
    assert ok.log[-1].source == "shifted_plan"


def test_soft_output_constraints_and_state_bounds(plant):
    soft = SoftOutputConstraints(y_min=[-np.inf, -0.05], y_max=[np.inf, 0.05], penalty=1e3)
    kw = {"x0": X_REST, "u0": U_REST, "output_constraints": soft,
          "state_bounds": ([-np.inf, -0.2, -np.inf, -np.inf, -np.inf, -np.inf],
                           [np.inf, 0.2, np.inf, np.inf, np.inf, np.inf])}
    ctrl = NMPCController(plant, _settings(Np=15), ONBOARD_LIMITS, backend="qpsolvers:daqp", **kw)
    res = run_closed_loop(ctrl, tank_simulator(), [2.0, 0.0], 30)
    assert set(res.sources) == {"qp"} and res.limit_violations() == 0
    x = np.array([0.5, 0.15, 0.12, 0.0, 3.0, 0.7])
    sols = {}
    for name, solver, form, backend in (
        ("sqp_condensed", "sqp", "condensed", "qpsolvers:daqp"),
        ("sqp_sparse", "sqp", "sparse", "qpsolvers:piqp"),
        ("ipopt", "ipopt", "condensed", "hildreth"),
    ):
        c = NMPCController(plant, _settings(Np=15, solver=solver, formulation=form, tol=1e-10,
                                            max_iter=50),
                           ONBOARD_LIMITS, backend=backend, estimator="state", **kw)
        sols[name] = c.solve_ocp(x, [2.0, 0.0], U_REST)
    for name in ("sqp_sparse", "ipopt"):
        np.testing.assert_allclose(sols[name][1], sols["sqp_condensed"][1], atol=1e-5)
    Z = sols["sqp_condensed"][0]
    assert Z[1:, 1].max() <= 0.2 + 1e-7  # the hard heave-velocity bound holds
    assert Z[2:, 2].max() > 0.05  # the soft pitch limit is exceeded early (ε > 0) ...


def test_typed_errors(plant):
    with pytest.raises(ValidationError, match="Nc"):
        NMPCSettings(Np=5, dt=0.1, Nc=6)
    with pytest.raises(ValidationError, match="shooting_dt"):
        NMPCSettings(Np=5, dt=0.1, shooting_dt=0.25)
    with pytest.raises(ValidationError, match="solver"):
        NMPCSettings(Np=5, dt=0.1, solver="newton")
    with pytest.raises(ValidationError, match="output_weight"):
        NMPCSettings(Np=5, dt=0.1, output_weight=-1.0)
    with pytest.raises(ValidationError, match="model"):
        NMPCController("not a model", _settings(), x0=X_REST)
    with pytest.raises(DimensionError):
        NMPCController(plant, _settings(), x0=np.zeros(3))
    with pytest.raises(ValidationError, match="estimator"):
        NMPCController(plant, _settings(), x0=X_REST, estimator="magic")
    ctrl = NMPCController(plant, _settings(), ONBOARD_LIMITS, x0=X_REST, u0=U_REST)
    with pytest.raises(DimensionError, match="y"):
        ctrl.make_step([0.0], [1.0, 0.0])
    u = ctrl.make_step([np.nan, 0.0], [1.0, 0.0])  # a NaN measurement: skipped, flagged
    assert ctrl.counters.invalid_measurement == 1 and np.all(u >= 0.7)
    strict = NMPCController(plant, _settings(), ONBOARD_LIMITS, x0=X_REST, u0=U_REST,
                            fallback=FallbackSettings(on_invalid_input="raise"))
    with pytest.raises(ValidationError, match="NaN"):
        strict.make_step([0.0, 0.0], [np.nan, 0.0])


def test_coarse_shooting_grid_and_input_limits(plant):
    ctrl = NMPCController(plant, _settings(Np=10, shooting_dt=0.3, substeps=2),
                          InputConstraints(u_min=0.7, u_max=10.0, du_min=-2.0, du_max=2.0),
                          backend="qpsolvers:daqp", x0=X_REST, u0=U_REST)
    res = run_closed_loop(ctrl, tank_simulator(), [1.0, 0.0], 150)
    assert res.limit_violations() == 0
    assert res.y_true[-1, 0] > 0.3  # on its way down to 1 m


def test_loop_compare_runs_nonlinear_controllers(plant):
    from mpc_casadi.sim.loop_compare import Scenario, compare_closed_loop

    def make(spec):
        return NMPCController(plant, _settings(Np=10, Nc=3), ONBOARD_LIMITS, backend=spec.name,
                              backend_settings=spec.settings, x0=X_REST, u0=U_REST)

    scen = Scenario("nmpc", make, tank_simulator, [1.0, 0.0], 8)
    res = compare_closed_loop(scen, ["hildreth", "qpsolvers:daqp"], reference="qpsolvers:quadprog")
    for row in res.rows:
        assert not row.error, row.error
        assert row.replay_agree == row.replay_steps == 8
        assert row.loop_limit_violations == 0 and row.loop_max_du_diff < 1e-6


def test_default_disturbance_kind_is_output_when_detectable():
    from mpc_casadi import LinearModel
    from mpc_casadi.estimation.ekf import offset_free_kinds
    from mpc_casadi.nmpc import DiscreteModel

    stable = LinearModel(np.array([[0.9, 0.1], [0.0, 0.8]]), np.eye(2), np.eye(2), DT)
    model = DiscreteModel.from_linear(stable)
    assert offset_free_kinds(model, DT, np.zeros(2), np.zeros(2)) == ["output", "input"]
    ctrl = NMPCController(model, _settings(Np=5, Nc=2), x0=np.zeros(2))
    assert ctrl.estimator.kind == "output"


def _nonlinear_subproblems(plant):
    """One RTI subproblem of Delphin2 (off the trim, limits active) in both forms."""
    from mpc_casadi.nmpc.transcription import MultipleShootingOCP

    ocp = MultipleShootingOCP(AugmentedDynamics(plant, "input"),
                              _settings(Np=12, Nc=4, output_weight=[500.0, 2000.0]),
                              ONBOARD_LIMITS)
    z0 = np.array([0.3, 0.1, 0.2, 0.05, 3.0, 1.0, 0.1, -0.1])
    U = np.tile([2.0, 3.0], (4, 1))
    lin = ocp.linearize(ocp.simulate(z0, U) + 0.01, U)  # with defects: a real multiple-shooting QP
    dz0 = np.full(8, 0.02)
    r = np.array([1.5, 0.0])
    return {form: (getattr(ocp, form)(lin, U[0]), dz0, r) for form in ("condensed", "sparse")}


@pytest.mark.parametrize("name", __import__("mpc_casadi.qp.solvers", fromlist=["x"])
                         .available_backends())
def test_nonlinear_subproblem_same_step_in_both_forms_on_every_backend(plant, name):
    from conftest import X_TOL, settings_for
    from test_nmpc_anchor import DU_TOL, _supports_equalities

    from mpc_casadi.core.quiet import c_stdout_silenced
    from mpc_casadi.qp.solvers import make_backend

    if name == "casadi:proxqp":
        pytest.skip("casadi's proxqp plugin stops early on these QPs (see test_nmpc_anchor)")
    subs = _nonlinear_subproblems(plant)
    ref_qp, dz0, r = subs["condensed"]
    ref = make_backend("qpsolvers:quadprog", ref_qp.problem(dz0, r)).solve()
    assert ref.status.value == "solved"
    prob = ref_qp.problem(dz0, r)
    assert int(np.sum(prob.G @ ref.x - prob.h > -1e-9)) >= 2  # limits shape this step
    dU_ref = ref_qp.step(ref.x, dz0)[0]
    tol = max(DU_TOL.get(name, 1e-7), X_TOL.get(name, 1e-7)) * (1 + np.abs(dU_ref).max())
    for form, (qp, _, _) in subs.items():
        if form == "sparse" and (name == "casadi:highs" or not _supports_equalities(name)):
            continue  # no sparse form on this backend (see test_nmpc_anchor)
        with c_stdout_silenced():
            sol = make_backend(name, qp.problem(dz0, r), settings_for(name)).solve()
        assert sol.status.has_iterate, (form, sol.status)
        np.testing.assert_allclose(qp.step(sol.x, dz0)[0], dU_ref, atol=tol, err_msg=form)


def test_compiled_functions_give_the_same_run(plant):
    runs = []
    for comp in (False, True):
        ctrl = NMPCController(plant, _settings(Np=10, compile=comp), ONBOARD_LIMITS,
                              backend="qpsolvers:daqp", x0=X_REST, u0=U_REST)
        runs.append(run_closed_loop(ctrl, tank_simulator(), [1.0, 0.0], 10).u)
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-12)


def test_casadi_integrator_matches_rk4(plant):
    outs = []
    for integ, sub in (("rk4", 20), ("cvodes", 1)):
        ctrl = NMPCController(plant, _settings(Np=6, Nc=2, integrator=integ, substeps=sub),
                              ONBOARD_LIMITS, backend="qpsolvers:daqp", x0=X_REST, u0=U_REST,
                              estimator="state")
        outs.append(ctrl.solve_ocp([0.2, 0.05, 0.1, 0.0, 2.0, 2.0], [1.0, 0.0], [2.0, 2.0])[1])
    np.testing.assert_allclose(outs[1], outs[0], atol=1e-5)


def test_limits_hold_under_random_bad_measurements(plant):
    """Spikes, NaNs and jumping set-points: the applied input always respects the limits."""
    rng = np.random.default_rng(4)
    ctrl = NMPCController(plant, _settings(Np=10, Nc=3, output_weight=[1e3, 1e3]),
                          ONBOARD_LIMITS, backend="hildreth", x0=X_REST, u0=U_REST,
                          fallback=FallbackSettings(max_innovation=[0.5, 0.3]))
    c = ctrl.constraints
    for _ in range(60):
        y = rng.normal([1.0, 0.0], [2.0, 0.5])
        if rng.random() < 0.2:
            y[rng.integers(2)] = np.nan
        u_prev = ctrl.u
        u = ctrl.make_step(y, rng.uniform([-1, -1], [4, 1]))
        assert np.all(u >= c.u_min) and np.all(u <= c.u_max)
        assert np.all(u - u_prev >= c.du_min - 1e-12) and np.all(u - u_prev <= c.du_max + 1e-12)
    assert ctrl.counters.invalid_measurement > 5


def test_every_cost_term_is_the_same_in_sqp_both_forms_and_ipopt(plant):
    """State, input and terminal weights: condensed SQP = sparse SQP = IPOPT."""
    kw = {"Np": 8, "Nc": 3, "state_weight": [0, 5.0, 0, 2.0, 0, 0], "input_weight": 0.3,
          "input_ref": [2.4, 2.6], "terminal_weight": [50.0, 10.0], "tol": 1e-11,
          "max_iter": 60}
    ctrls = {
        "condensed": NMPCController(plant, _settings(solver="sqp", **kw), ONBOARD_LIMITS,
                                    backend="qpsolvers:daqp", x0=X_REST, estimator="state"),
        "sparse": NMPCController(plant, _settings(solver="sqp", formulation="sparse", **kw),
                                 ONBOARD_LIMITS, backend="casadi:qrqp", x0=X_REST,
                                 estimator="state"),
        "ipopt": NMPCController(plant, _settings(solver="ipopt", **{**kw, "tol": 1e-12}),
                                ONBOARD_LIMITS, x0=X_REST, estimator="state"),
    }
    for x, u, r in _random_states(4, seed=2):
        U = {k: c.solve_ocp(x, r, u)[1] for k, c in ctrls.items()}
        np.testing.assert_allclose(U["sparse"], U["condensed"], atol=1e-6)
        np.testing.assert_allclose(U["ipopt"], U["condensed"], atol=1e-6)
    # the weights matter: without them the answer differs
    plain = NMPCController(plant, _settings(solver="sqp", Np=8, Nc=3, tol=1e-11, max_iter=60),
                           ONBOARD_LIMITS, backend="qpsolvers:daqp", x0=X_REST,
                           estimator="state")
    assert np.abs(plain.solve_ocp(x, r, u)[1] - U["condensed"]).max() > 1e-3


def test_compile_falls_back_without_a_compiler(plant, monkeypatch):
    import shutil

    monkeypatch.setattr(shutil, "which", lambda _name: None)
    with pytest.warns(RuntimeWarning, match="compiling"):
        ctrl = NMPCController(plant, _settings(Np=5, Nc=2, compile=True), ONBOARD_LIMITS,
                              backend="qpsolvers:daqp", x0=X_REST, u0=U_REST)
    u = ctrl.make_step([0.0, 0.0], [1.0, 0.0])
    assert np.all(u >= 0.7) and ctrl.log[-1].source == "qp"


@pytest.mark.parametrize("form", ["condensed", "sparse"])
@pytest.mark.parametrize("du_weight", [1.25, 0.0])
def test_prepared_subproblem_equals_the_validated_one(plant, form, du_weight):
    """The step QP is built without re-validation; it is the same QP, with the same convexity."""
    from mpc_casadi.nmpc.transcription import PreparedQP

    ctrl = NMPCController(plant, _settings(Np=12, Nc=4, formulation=form, du_weight=du_weight,
                                           output_weight=[1.0, 2.0]),
                          ONBOARD_LIMITS, backend="qpsolvers:daqp", x0=X_REST, u0=U_REST)
    run_closed_loop(ctrl, tank_simulator(), [1.0, 0.0], 4)
    for prob in ctrl.solved_problems():
        assert isinstance(prob, PreparedQP)
        checked = QPProblem(prob.P, prob.q, prob.G, prob.h, prob.A, prob.b)
        np.testing.assert_array_equal(checked.P, prob.P)  # already symmetric
        assert prob.is_convex() == checked.is_convex() is True
        # the structural answer is used only where the structure proves it
        known = prob.__dict__["_convex"]
        if form == "condensed":
            assert known is (True if du_weight > 0 else None)
        else:
            assert known is True


def test_prepared_subproblem_rejects_a_diverged_linearisation():
    from mpc_casadi.nmpc.transcription import prepared_qp

    P = np.eye(2)
    assert prepared_qp(True, P=P, q=np.zeros(2)).is_convex()
    with pytest.raises(ValidationError):
        prepared_qp(True, P=P, q=np.array([np.nan, 0.0]))
    # a non-convex P is found by the eigenvalue test when the structure says nothing
    assert not prepared_qp(None, P=np.diag([1.0, -1.0]), q=np.zeros(2)).is_convex()


@pytest.mark.parametrize("fallback", [False, True])
def test_buffered_call_equals_the_casadi_call(plant, fallback):
    """The numpy-buffer evaluation (and its fallback) gives the CasADi call's numbers."""
    from mpc_casadi.core.buffers import BufferedCall

    dyn = AugmentedDynamics(plant, "input")
    fun = with_jacobians(dyn.step_function(0.1, 2))  # sparse Jacobians: densified
    call = BufferedCall(fun)
    if fallback:
        call._eval = call._call
    rng = np.random.default_rng(3)
    for _ in range(3):
        z, u = rng.uniform(-1, 1, dyn.nz), rng.uniform(0.7, 10, dyn.nu)
        for got, ref in zip(call(z, u), fun(z, u), strict=True):
            ref = np.asarray(ref)
            np.testing.assert_array_equal(got, ref.reshape(-1) if got.ndim == 1 else ref)
