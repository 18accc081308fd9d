import sys

import casadi as ca
import numpy as np
import pytest
from conftest import random_qp

from mpc_casadi import (
    BackendNotAvailableError,
    FallbackSettings,
    LinearModel,
    MPCController,
    MPCSettings,
    ValidationError,
    as_linear_model,
)
from mpc_casadi.codegen.casadi_export import casadi_step
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.quiet import c_stdout_silenced
from mpc_casadi.delphin2.paper_study import DEFAULT_WEIGHTS, StudyConfig, run_case
from mpc_casadi.delphin2.presets import ONBOARD, Delphin2Tuning, delphin2_controller
from mpc_casadi.estimation.observer import AugmentedObserver
from mpc_casadi.linear.formulation import build_formulation
from mpc_casadi.sim.loop_analysis import unconstrained_loop

ct = pytest.importorskip("control")


def small_plant(dt=0.1):
    """A damped oscillator and an integrator, two inputs, two outputs (continuous)."""
    A = np.array([[0.0, 1.0, 0.0], [-2.0, -0.4, 0.0], [0.0, 0.0, 0.0]])
    B = np.array([[0.0, 0.0], [1.0, 0.3], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return LinearModel(A, B, C, None, ("p", "v", "q"), ("f", "g"), ("y_p", "y_q"))


# -- python-control bridge ---------------------------------------------------------------------
def test_to_control_and_back_continuous_and_discrete():
    m = small_plant()
    for model in (m, m.discretize(0.1)):
        sys_ = model.to_control()
        assert isinstance(sys_, ct.StateSpace)
        assert sys_.isdtime(strict=True) == model.is_discrete
        assert sys_.state_labels == list(model.state_names)
        assert sys_.input_labels == list(model.input_names)
        assert sys_.output_labels == list(model.output_names)
        back = LinearModel.from_control(sys_)
        assert back.dt == model.dt
        assert back.state_names == model.state_names
        assert back.input_names == model.input_names
        assert back.output_names == model.output_names
        np.testing.assert_array_equal(back.A, model.A)
        np.testing.assert_array_equal(back.B, model.B)
        np.testing.assert_array_equal(back.C, model.C)


def test_zoh_agrees_with_python_control_sample():
    m = small_plant()
    ours = m.discretize(0.1)
    theirs = LinearModel.from_control(m.to_control().sample(0.1, method="zoh"))
    np.testing.assert_allclose(theirs.A, ours.A, atol=1e-12)
    np.testing.assert_allclose(theirs.B, ours.B, atol=1e-12)
    assert theirs.dt == pytest.approx(0.1)


def test_from_control_transfer_function():
    m = LinearModel.from_control(ct.tf([1.0], [1.0, 2.0, 1.0], 0.1))
    assert m.dt == pytest.approx(0.1) and m.nx == 2
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(m.A)), [-1.0, -1.0], atol=1e-6)


def test_from_control_rejects_feedthrough_and_unknown_dt():
    with pytest.raises(ValidationError, match="feed-through D"):
        LinearModel.from_control(ct.ss([[-1.0]], [[1.0]], [[1.0]], [[0.5]]))
    with pytest.raises(ValidationError, match="unspecified sample time"):
        LinearModel.from_control(ct.ss([[0.5]], [[1.0]], [[1.0]], [[0.0]], True))
    with pytest.raises(ValidationError, match="plant must be a LinearModel, got ndarray"):
        as_linear_model(np.eye(2))
    with pytest.raises(ValidationError, match="feed-through"):
        MPCController(ct.ss([[0.5]], [[1.0]], [[1.0]], [[1.0]], 0.1), MPCSettings(5, 2))


def test_controller_and_formulation_accept_statespace():
    plant = small_plant().discretize(0.1)
    settings = MPCSettings(20, 4, du_weight=0.5)
    lim = InputConstraints([-1.0, -1.0], [1.0, 1.0], [-0.2, -0.2], [0.2, 0.2])
    a = MPCController(plant, settings, lim)
    b = MPCController(plant.to_control(), settings, lim)
    for name in ("A", "B", "C", "dt", "state_names", "input_names", "output_names"):
        np.testing.assert_array_equal(getattr(b.plant, name), getattr(plant, name))
    np.testing.assert_array_equal(a.formulation.E, b.formulation.E)
    f = build_formulation(plant.to_control(), settings, lim)
    np.testing.assert_array_equal(f.E, a.formulation.E)
    for k in range(30):
        y = np.array([np.sin(0.1 * k), 0.1 * k])
        np.testing.assert_array_equal(a.make_step(y, [1.0, 0.5]), b.make_step(y, [1.0, 0.5]))
    with pytest.raises(ValidationError, match="must be discrete"):
        MPCController(small_plant().to_control(), settings)


def test_core_works_without_python_control(monkeypatch):
    monkeypatch.setitem(sys.modules, "control", None)  # import control → ImportError
    plant = small_plant().discretize(0.1)
    ctrl = MPCController(plant, MPCSettings(20, 4))
    loop = unconstrained_loop(ctrl)  # poles and verdict need no python-control
    assert loop.poles.shape == (loop.A.shape[0],)
    with pytest.raises(BackendNotAvailableError, match=r"pip install 'control>=0\.10'"):
        plant.to_control()
    with pytest.raises(BackendNotAvailableError, match="python-control"):
        loop.input_margins()


# -- unconstrained loop ------------------------------------------------------------------------
def _simulate_linear(ctrl, plant, r, steps):
    """The controller's own make_step on a linear plant (true state x, y = C x)."""
    x = np.zeros(plant.nx)
    ys, us = [], []
    for _ in range(steps):
        y = plant.C @ x
        u = ctrl.make_step(y, r)
        ys.append(y)
        us.append(u)
        x = plant.A @ x + plant.B @ u
    return np.array(ys), np.array(us)


def _simulate_loop(loop, r, steps):
    xcl = np.zeros(loop.A.shape[0])
    out = []
    for _ in range(steps):
        out.append(loop.C @ xcl + loop.D @ r)
        xcl = loop.A @ xcl + loop.B @ r
    return np.array(out)


@pytest.mark.parametrize("form", ["predictor", "filter"])
@pytest.mark.parametrize("mismatch", [False, True])
def test_loop_matrices_reproduce_the_controller(form, mismatch):
    model = small_plant().discretize(0.1)
    settings = MPCSettings(15, 3, du_weight=0.2)
    from mpc_casadi.core.augmented import augment

    obs = AugmentedObserver.dual_lqr(augment(model), R=np.eye(2), form=form)
    ctrl = MPCController(
        model, settings, observer=obs, fallback=FallbackSettings(max_innovation=np.inf)
    )
    plant = model
    if mismatch:  # a plant that differs from the controller's model
        plant = LinearModel(model.A * 0.98, model.B * 1.1, model.C, model.dt)
    loop = unconstrained_loop(ctrl, plant)
    r = np.array([1.0, -0.5])
    ys, us = _simulate_linear(ctrl, plant, r, 150)
    out = _simulate_loop(loop, r, 150)
    np.testing.assert_allclose(out[:, :2], ys, atol=1e-9)
    np.testing.assert_allclose(out[:, 2:], us, atol=1e-9)
    # python-control's own closed loop of plant and controller has the same poles
    P = ct.ss(plant.A, plant.B, plant.C, 0, plant.dt)
    cl = ct.feedback(P, loop.controller(), sign=+1)
    np.testing.assert_allclose(np.sort_complex(cl.poles()), np.sort_complex(loop.poles), atol=1e-6)
    assert loop.to_control().isdtime(strict=True)


def test_nominal_poles_are_state_feedback_and_observer_poles():
    """Separation principle: on its own model the loop's poles are those of A−BK and A−LC."""
    ctrl = delphin2_controller(Delphin2Tuning(Np=50, r=1.25))
    f, aug = ctrl.formulation, ctrl.formulation.augmented
    K = np.linalg.solve(f.hard_E, f.Fq[: f.n_du])[: ctrl.nu]
    expected = np.concatenate(
        [np.linalg.eigvals(aug.A - aug.B @ K), np.linalg.eigvals(aug.A - ctrl.observer.L @ aug.C)]
    )
    loop = unconstrained_loop(ctrl)
    np.testing.assert_allclose(np.sort(np.abs(loop.poles)), np.sort(np.abs(expected)), atol=1e-6)


# The Delphin2 study's verdicts on the nonlinear plant with the thrust limits (`mpc-casadi
# reproduce`, seed 0): Np = 25 unstable at every R̄; Np = 50 stable up to r = 2.2; Np = 75 up to
# r = 21; Np = 100 at every R̄. The linear unconstrained loop on the controller's model gives the
# same verdict in every one of the 36 cases and for the onboard preset.
STUDY_STABLE_UP_TO = {25: 0.0, 50: 2.2003, 75: 21.1227, 100: np.inf}


@pytest.mark.parametrize("Np", sorted(STUDY_STABLE_UP_TO))
def test_loop_verdict_matches_the_study(Np):
    for r in DEFAULT_WEIGHTS:
        loop = unconstrained_loop(delphin2_controller(Delphin2Tuning(Np=Np, r=r)))
        assert loop.stable == (r <= STUDY_STABLE_UP_TO[Np]), (Np, r, loop.spectral_radius)
    assert unconstrained_loop(delphin2_controller(ONBOARD)).stable


@pytest.mark.parametrize(
    "Np,r", [(25, 1.25), (50, 2.2003), (50, 3.873), (75, 21.1227), (75, 37.1806)]
)
def test_loop_verdict_matches_nonlinear_simulation_at_the_boundaries(Np, r):
    """The nonlinear, constrained tank test on both sides of each stability boundary."""
    cfg = StudyConfig(horizons=(Np,), weights=(r,), include_onboard=False)
    tuning = Delphin2Tuning(Np=Np, r=r)
    row, _ = run_case(tuning, cfg)
    assert row["stable"] == unconstrained_loop(delphin2_controller(tuning)).stable


@pytest.mark.parametrize("Np,r,stable", [(25, 1.25, False), (100, 3.873, True)])
def test_linear_loop_diverges_exactly_when_a_pole_is_outside(Np, r, stable):
    ctrl = delphin2_controller(
        Delphin2Tuning(Np=Np, r=r),
        constraints=InputConstraints.unconstrained(2),
        u0=[0.0, 0.0],
        fallback=FallbackSettings(max_innovation=np.inf),
    )
    loop = unconstrained_loop(ctrl)
    assert loop.stable is stable
    target = np.array([1.0, 0.0])
    ys, _ = _simulate_linear(ctrl, ctrl.plant, target, 3000)
    err = np.abs(ys - target).max(axis=1)
    if stable:
        assert err[-1] < 1e-6
    else:
        assert err[-1] > 1e6 * err[:500].max()
        # asymptotically the envelope grows by the spectral radius per step
        rate = (err[-100:].max() / err[-600:-500].max()) ** (1 / 500)
        assert rate == pytest.approx(loop.spectral_radius, abs=1e-3)


def test_input_margins_stable_loop():
    loop = unconstrained_loop(delphin2_controller(Delphin2Tuning(Np=100, r=3.873)))
    margins = loop.input_margins()
    assert [m.channel for m in margins] == list(loop.plant.input_names)
    for m in margins:
        assert m.gain_margin > 1.0 and m.phase_margin > 0.0 and 0 < m.stability_margin < 1
        assert 0 < m.gain_crossover < m.phase_crossover < np.pi / loop.dt
        # a disk margin α guarantees PM ≥ 2·atan(α/2) and GM ≥ (1 + α/2)/(1 − α/2)
        a = m.disk_margin
        assert m.phase_margin >= np.rad2deg(2 * np.arctan(a / 2)) - 1e-6
        assert m.gain_margin >= (1 + a / 2) / (1 - a / 2) - 1e-6
        assert m.stability_margin >= a / (2 + a) - 1e-6  # |1 + L| ≥ α/(2 + α) on the disk


def test_loop_rejects_mismatched_plant():
    ctrl = MPCController(small_plant().discretize(0.1), MPCSettings(10, 2))
    with pytest.raises(ValidationError, match="differs"):
        unconstrained_loop(ctrl, small_plant().discretize(0.2))
    with pytest.raises(ValidationError, match="inputs"):
        unconstrained_loop(ctrl, LinearModel(np.eye(1) * 0.5, [[1.0]], [[1.0]], 0.1))


# -- CasADi step function ----------------------------------------------------------------------
def _run_reference(backend="qpsolvers:quadprog", formulation="condensed", steps=160):
    from dataclasses import replace

    from mpc_casadi.delphin2.presets import tank_simulator
    from mpc_casadi.sim.closed_loop import run_closed_loop

    tuning = Delphin2Tuning(Np=50, r=1.25, backend=backend)
    ctrl = delphin2_controller(tuning, backend_settings=None)
    if formulation != "condensed":
        ctrl = MPCController(
            ctrl.plant,
            replace(tuning.settings(), formulation=formulation),
            ctrl.constraints,
            backend=backend,
            u0=ctrl.initial_input,
        )
    run_closed_loop(ctrl, tank_simulator(u0=ctrl.u), [1.0, 0.0], steps)
    return ctrl


@pytest.fixture(scope="module")
def reference_run():
    """The Fig. 2 dive (Np = 50, R̄ = 1.25) for 16 s with an exact QP backend (quadprog)."""
    return _run_reference()


@pytest.mark.parametrize("plugin", ["qrqp", "osqp", "qpoases", "daqp"])
def test_casadi_step_equals_the_controller(plugin, reference_run):
    if not ca.has_conic(plugin):
        pytest.skip(f"CasADi without {plugin}")
    ctrl = reference_run
    f = casadi_step(ctrl, plugin=plugin)
    free = casadi_step(ctrl, constrained=False)
    assert f.name_in() == ["x_hat", "r", "u_prev"] and f.name_out() == ["u", "du"]
    u_prev, r = ctrl.initial_input, np.array([1.0, 0.0])
    active = 0
    with c_stdout_silenced():
        for rec in ctrl.log:
            assert rec.source == "qp"
            u, du = (np.asarray(v).ravel() for v in f(rec.x_hat, r, u_prev))
            np.testing.assert_allclose(u, rec.u, atol=1e-6)
            np.testing.assert_allclose(du, rec.u - u_prev, atol=1e-6)
            u_free = np.asarray(free(rec.x_hat, r, u_prev)[0]).ravel()
            active += bool(np.abs(u_free - rec.u).max() > 1e-3)
            u_prev = rec.u
    assert active >= 10  # the sequence includes steps where the limits bind


def test_casadi_unconstrained_law_is_eq_11():
    ctrl = delphin2_controller(Delphin2Tuning(Np=50, r=1.25))
    f = casadi_step(ctrl, constrained=False)
    rng = np.random.default_rng(3)
    form = ctrl.formulation
    for _ in range(20):
        x = rng.standard_normal(form.augmented.nx)
        r = rng.standard_normal(2)
        u_prev = rng.uniform(1, 5, 2)
        du_ref = form.unconstrained(x, r)[:2]
        u, du = (np.asarray(v).ravel() for v in f(x, r, u_prev))
        np.testing.assert_allclose(du, du_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(u, u_prev + du_ref, rtol=1e-10, atol=1e-12)


def test_casadi_step_sparse_formulation_and_symbolic_use():
    # the sparse P is only semidefinite (no quadprog): Clarabel, 40 steps
    ctrl = _run_reference("qpsolvers:clarabel", formulation="sparse", steps=40)
    assert ctrl.counters.qp == len(ctrl.log)
    f = casadi_step(ctrl)
    u_prev, r = ctrl.initial_input, np.array([1.0, 0.0])
    for rec in ctrl.log:
        np.testing.assert_allclose(np.asarray(f(rec.x_hat, r, u_prev)[0]).ravel(), rec.u, atol=1e-6)
        u_prev = rec.u
    # embedded in a CasADi graph: the step composed with itself on MX symbols
    x = ca.MX.sym("x", ctrl.formulation.augmented.nx)
    u0 = ca.MX.sym("u0", 2)
    u1 = f(x, ca.DM(r), u0)[0]
    u2 = f(x, ca.DM(r), u1)[0]
    g = ca.Function("two_steps", [x, u0], [u2])
    rec = ctrl.log[5]
    out = np.asarray(g(rec.x_hat, ctrl.log[4].u)).ravel()
    assert np.all(out >= ctrl.constraints.u_min - 1e-9) and np.all(out <= ctrl.constraints.u_max)


def test_casadi_step_unknown_plugin():
    ctrl = delphin2_controller()
    with pytest.raises(BackendNotAvailableError, match="no CasADi conic plugin"):
        casadi_step(ctrl, plugin="no_such_qp")


# -- qpsolvers export ---------------------------------------------------------------------------
def test_qpproblem_to_qpsolvers_roundtrip():
    qpsolvers = pytest.importorskip("qpsolvers")
    prob = random_qp(7)
    exported = prob.to_qpsolvers()
    assert isinstance(exported, qpsolvers.Problem)
    for name in ("P", "q", "G", "h", "A", "b", "lb", "ub"):
        np.testing.assert_array_equal(getattr(exported, name), getattr(prob, name))
    sol = qpsolvers.solve_problem(exported, solver="quadprog")
    res = prob.residuals(sol.x, sol.z, sol.y, sol.z_box)
    assert res.within(1e-8)
    # the controller's QPs export too
    ctrl = delphin2_controller()
    qp = ctrl.formulation.problem(np.zeros(8), np.array([1.0, 0.0]), ctrl.initial_input)
    x = qpsolvers.solve_problem(qp.to_qpsolvers(), solver="quadprog").x
    assert qp.residuals(x).primal <= 1e-9
