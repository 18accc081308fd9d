"""Terminal cost, preview, move blocking, Laguerre and hard output constraints: anchors and C."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg
from conftest import settings_for

import mpc_casadi as mc
from mpc_casadi.codegen import CompiledController, build_shared, generate
from mpc_casadi.core.errors import CodegenError, DimensionError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.delphin2.c_trace import errors, record, replay
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller
from mpc_casadi.linear.parameterisation import laguerre_functions
from mpc_casadi.qp.solvers import make_backend

# a lightly damped two-mass system: 4 states, 2 inputs, 2 outputs, discretised at 0.1 s
_A = np.array([[0, 1, 0, 0], [-2.0, -0.2, 1.0, 0], [0, 0, 0, 1], [1.0, 0, -1.5, -0.1]], dtype=float)
_B = np.array([[0, 0], [1.0, 0], [0, 0], [0, 0.5]])
_C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
PLANT = mc.LinearModel(_A, _B, _C).discretize(0.1)
LIMITS = mc.InputConstraints(u_min=[-1.0, -1.0], u_max=[1.0, 1.0], du_min=-0.3, du_max=0.3)
BASE = mc.MPCSettings(Np=20, Nc=6, du_weight=0.5, output_weight=[1.0, 2.0])


def _ctrl(settings=BASE, backend=None, **kw):
    """A controller on the test plant (Hildreth for condensed, Clarabel for sparse by default)."""
    if backend is None:
        backend = "hildreth" if settings.formulation == "condensed" else "qpsolvers:clarabel"
    kw.setdefault("constraints", LIMITS)
    return mc.MPCController(PLANT, settings, backend=backend, **kw)


def _loop(ctrl, steps=80, r=(0.2, 0.1), x0=None, preview=None):
    """Controller on the linear plant itself (no mismatch); returns inputs and outputs."""
    x = np.zeros(PLANT.nx) if x0 is None else np.asarray(x0, float)
    us, ys = [], []
    for k in range(steps):
        y = PLANT.C @ x
        ref = preview(k) if preview is not None else np.asarray(r, float)
        u = ctrl.make_step(y, ref)
        x = PLANT.A @ x + PLANT.B @ u
        us.append(u)
        ys.append(y)
    return np.array(us), np.array(ys)


NEUTRAL = {
    "terminal_zero": dict(terminal_weight=np.zeros((6, 6))),
    "blocks_of_one": dict(move_blocks=(1,) * 6),
    "laguerre_a0_N_eq_Nc": dict(laguerre=(0.0, 6)),
}


@pytest.mark.parametrize("name", list(NEUTRAL))
@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_neutral_settings_are_todays_controller(name, formulation):
    base = dataclasses.replace(BASE, formulation=formulation)
    new = dataclasses.replace(base, **NEUTRAL[name])
    c_old, c_new = _ctrl(base), _ctrl(new)
    x, r, u = np.arange(1.0, 7.0) / 7, np.array([0.3, -0.2]), np.array([0.1, -0.2])
    p_old = c_old.formulation.problem(x, r, u)
    p_new = c_new.formulation.problem(x, r, u)
    for key in ("P", "q", "G", "h", "A", "b"):
        a, b = getattr(p_old, key), getattr(p_new, key)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-12 * max(1.0, np.abs(a).max()))
    u_old, _ = _loop(c_old)
    u_new, _ = _loop(c_new)
    assert c_old.counters.qp == 80  # a real closed loop, not two controllers holding
    np.testing.assert_allclose(u_new, u_old, rtol=0, atol=1e-12)


def test_constant_preview_is_the_constant_setpoint(backend_name):
    s = settings_for(backend_name)
    r = np.array([0.2, 0.1])
    c_old = _ctrl(backend=backend_name, backend_settings=s)
    c_new = _ctrl(backend=backend_name, backend_settings=s)
    q_old = c_old.formulation.vectors(np.ones(6), r, np.zeros(2))["q"]
    q_new = c_new.formulation.vectors(np.ones(6), np.tile(r, (BASE.Np, 1)), np.zeros(2))["q"]
    np.testing.assert_allclose(q_new, q_old, rtol=1e-12, atol=1e-12)
    u_old, _ = _loop(c_old, 30, r=r)
    u_new, _ = _loop(c_new, 30, preview=lambda k: np.tile(r, (BASE.Np, 1)))
    np.testing.assert_allclose(u_new, u_old, atol=1e-7)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_preview_tracks_a_ramp_better(formulation):
    settings = dataclasses.replace(BASE, formulation=formulation)
    ramp = lambda t: np.array([0.004 * max(t - 20, 0), 0.0])  # noqa: E731
    horizon = lambda k: np.array([ramp(k + 1 + i) for i in range(BASE.Np)])  # noqa: E731
    _, y_const = _loop(_ctrl(settings), 120, preview=lambda k: ramp(k))
    _, y_prev = _loop(_ctrl(settings), 120, preview=horizon)
    ref = np.array([ramp(k) for k in range(120)])
    err_const = np.abs(y_const[:, 0] - ref[:, 0])[20:].mean()
    err_prev = np.abs(y_prev[:, 0] - ref[:, 0])[20:].mean()
    assert err_prev < 0.2 * err_const, (err_prev, err_const)


def test_preview_shape_is_checked():
    c = _ctrl()
    with pytest.raises(DimensionError, match=r"\(Np, ny\)"):
        c.make_step([0.0, 0.0], np.zeros((BASE.Np - 1, 2)))


def test_riccati_terminal_with_full_horizon_is_lqr():
    """With ΔU free over the whole horizon, the Riccati terminal cost makes MPC the LQR."""
    s = mc.MPCSettings(
        Np=8, Nc=8, du_weight=0.5, output_weight=[1.0, 2.0], terminal_weight="riccati"
    )
    c = mc.MPCController(PLANT, s)
    aug = c.formulation.augmented
    P = scipy.linalg.solve_discrete_are(
        aug.A, aug.B, aug.C.T @ np.diag([1.0, 2.0]) @ aug.C, np.diag([0.5, 0.5])
    )
    R = np.diag([0.5, 0.5])
    K = np.linalg.solve(R + aug.B.T @ P @ aug.B, aug.B.T @ P @ aug.A)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, r = rng.normal(size=6), rng.normal(size=2)
        e = x - np.concatenate([np.zeros(4), r])
        du = c.formulation.unconstrained(x, r)[:2]
        np.testing.assert_allclose(du, -K @ e, rtol=1e-8, atol=1e-10)


def _unconstrained_poles(ctrl) -> np.ndarray:
    """Poles of the augmented model under the unconstrained receding-horizon law."""
    f = ctrl.formulation
    n = f.n_du
    Kx = np.linalg.solve(f.hard_E, f.Fq[:n])
    T = np.eye(n) if f.T is None else f.T
    Kx = (T @ Kx)[: ctrl.nu]
    aug = f.augmented
    return np.linalg.eigvals(aug.A - aug.B @ Kx)


@pytest.mark.parametrize("r", [0.4, 1.25, 3.87])
def test_riccati_terminal_cost_stabilises_the_short_horizon(r):
    tuning = dataclasses.replace(PAPER_FIG2, Np=25, r=r)
    plain = delphin2_controller(tuning)
    settings = dataclasses.replace(tuning.settings(), terminal_weight="riccati")
    term = mc.MPCController(plain.plant, settings, plain.constraints)
    # the study found Np = 25 unstable at every weight: so is its linear unconstrained loop
    assert np.max(np.abs(_unconstrained_poles(plain))) > 1.0
    assert np.max(np.abs(_unconstrained_poles(term))) < 1.0
    # the terminal cost moves the slowest pole inwards
    assert (
        np.max(np.abs(_unconstrained_poles(term)))
        <= np.max(np.abs(_unconstrained_poles(plain))) + 1e-12
    )


@pytest.mark.parametrize("blocks", [(1, 1, 2, 2), (2, 4), (6,)], ids=["1-1-2-2", "2-4", "6"])
def test_move_blocking_holds_the_input_inside_blocks(blocks):
    c = _ctrl(dataclasses.replace(BASE, move_blocks=blocks, constrained_moves=None))
    f = c.formulation
    assert f.n_du == len(blocks) * 2
    x, r = np.ones(6) * 0.2, np.array([0.5, -0.5])
    sol = c.backend
    sol.update(**f.vectors(x, r, np.zeros(2)))
    plan = f.delta_u(sol.solve().x).reshape(6, 2)
    starts = np.cumsum((0, *blocks[:-1]))
    others = [k for k in range(6) if k not in starts]
    np.testing.assert_array_equal(plan[others], 0.0)
    u, _ = _loop(c, 60)
    assert np.all(np.abs(u) <= 1.0 + 1e-12)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize("param", [dict(move_blocks=(1, 2, 3)), dict(laguerre=(0.5, 3))])
def test_parameterised_step_agrees_with_reference(backend_name, param, formulation):
    """Every backend, condensed and sparse, against quadprog on the condensed problem."""
    if backend_name == "casadi:qrqp" and formulation == "sparse":
        pytest.skip("casadi:qrqp needs 30+ s on the sparse QP here (a documented stall)")
    s = settings_for(backend_name)
    settings = dataclasses.replace(BASE, formulation=formulation, **param)
    ctrl = _ctrl(settings, backend=backend_name, backend_settings=s)
    ref = _ctrl(dataclasses.replace(BASE, **param), backend="qpsolvers:quadprog")
    rng = np.random.default_rng(0)
    solved = 0
    for _ in range(5):
        x, r = rng.normal(size=6) * 0.3, rng.normal(size=2) * 0.5
        u_prev = rng.uniform(-0.5, 0.5, size=2)
        answers = []
        for c in (ctrl, ref):
            c.backend.update(**c.formulation.vectors(x, r, u_prev))
            answers.append(c.backend.solve())
        assert answers[1].status is SolverStatus.SOLVED
        if answers[0].status is SolverStatus.SOLVED:  # a "solved" must be right
            solved += 1
            np.testing.assert_allclose(
                ctrl.formulation.delta_u(answers[0].x),
                ref.formulation.delta_u(answers[1].x),
                atol=2e-4,
            )
    assert solved or ctrl.backend.problem.A is not None, "the backend solved none"


def test_laguerre_functions_are_orthonormal_and_shrink_the_qp():
    lk = laguerre_functions(0.6, 4, 200)
    np.testing.assert_allclose(lk.T @ lk, np.eye(4), atol=1e-10)
    c = _ctrl(dataclasses.replace(BASE, Nc=20, laguerre=(0.6, 3)))
    assert c.formulation.n_du == 6 and c.formulation.delta_u(np.ones(6)).shape == (40,)
    u, y = _loop(c, 150)
    assert np.all(np.abs(u) <= 1.0 + 1e-12)
    np.testing.assert_allclose(y[-1], [0.2, 0.1], atol=2e-3)


@pytest.mark.parametrize(
    "bad",
    [
        dict(move_blocks=(2, 2)),
        dict(move_blocks=(0, 6)),
        dict(laguerre=(1.0, 3)),
        dict(laguerre=(0.5, 7)),
        dict(laguerre=(0.5, 3), move_blocks=(6,)),
        dict(terminal_weight="lqr"),
        dict(terminal_weight=[[1.0, 2.0], [0.0, -1.0]]),
    ],
)
def test_bad_feature_settings_are_typed_errors(bad):
    with pytest.raises(ValidationError):
        dataclasses.replace(BASE, **bad)


def test_terminal_weight_of_wrong_size_is_a_dimension_error():
    with pytest.raises(DimensionError, match="6×6"):
        _ctrl(dataclasses.replace(BASE, terminal_weight=np.eye(3)))


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_hard_output_ceiling_holds_in_closed_loop(formulation):
    ceiling = mc.OutputConstraints(y_min=[-np.inf, -np.inf], y_max=[0.15, np.inf])
    backend = "hildreth" if formulation == "condensed" else "qpsolvers:clarabel"
    c = _ctrl(
        dataclasses.replace(BASE, formulation=formulation),
        output_constraints=ceiling,
        backend=backend,
    )
    _, y = _loop(c, 100, r=(0.2, 0.1))
    assert y[:, 0].max() <= 0.15 + 1e-6, y[:, 0].max()
    assert y[-1, 0] > 0.149  # it rides the ceiling below the set-point
    assert c.counters.qp == 100


def test_hard_output_constraints_every_backend_agrees(backend_name):
    s = settings_for(backend_name)
    ceiling = mc.OutputConstraints(y_min=[-0.2, -np.inf], y_max=[0.15, 0.05], horizon=10)
    c = _ctrl(backend=backend_name, backend_settings=s, output_constraints=ceiling)
    ref = _ctrl(backend="qpsolvers:quadprog", output_constraints=ceiling)
    x, r, u_prev = np.full(6, 0.01), np.array([0.3, 0.2]), np.zeros(2)
    for ctrl in (c, ref):
        ctrl.backend.update(**ctrl.formulation.vectors(x, r, u_prev))
    sa, sb = c.backend.solve(), ref.backend.solve()
    assert sb.status is SolverStatus.SOLVED
    if sa.status is SolverStatus.SOLVED:
        np.testing.assert_allclose(sa.x[:2], sb.x[:2], atol=2e-4)


def test_infeasible_hard_output_constraint_is_reported_and_limits_hold():
    # the ceiling is below the current output and the rate limit cannot bring it down in time
    ceiling = mc.OutputConstraints(y_min=[-np.inf, -np.inf], y_max=[0.0, np.inf], horizon=1)
    c = _ctrl(output_constraints=ceiling, backend="qpsolvers:quadprog")
    x = np.array([0.5, 0.5, 0.0, 0.0])  # above the ceiling and rising
    y = PLANT.C @ x
    for _ in range(3):
        u = c.make_step(y, [0.0, 0.0])
        assert np.all(np.abs(u) <= 1.0)
    statuses = [rec.status for rec in c.log]
    assert SolverStatus.PRIMAL_INFEASIBLE in statuses, statuses
    assert all(
        rec.source != "qp"
        for rec, st in zip(c.log, statuses, strict=True)
        if st is SolverStatus.PRIMAL_INFEASIBLE
    )


def test_output_constraints_validation():
    with pytest.raises(ValidationError, match="y_min must be ≤ y_max"):
        mc.OutputConstraints(y_min=[1.0], y_max=[0.0])
    with pytest.raises(ValidationError, match="output_constraints"):
        _ctrl(output_constraints="ceiling")
    with pytest.raises(DimensionError):
        _ctrl(output_constraints=mc.OutputConstraints(y_min=[0.0], y_max=[1.0]))


def test_soft_and_hard_together():
    soft = mc.SoftOutputConstraints(y_min=[-np.inf, -np.inf], y_max=[0.1, np.inf])
    hard = mc.OutputConstraints(y_min=[-np.inf, -np.inf], y_max=[0.2, np.inf])
    c = _ctrl(output_constraints=(soft, hard))
    _, y = _loop(c, 100, r=(0.3, 0.0))
    assert y[:, 0].max() <= 0.2 + 1e-6


# -- generated C ---------------------------------------------------------------------------------
def _c_roundtrip(tmp_path, ctrl, precision):
    tr = record(ctrl, 300)
    res = generate(ctrl, tmp_path / precision, precision=precision)
    out = replay(CompiledController(res, build_shared(res)), tr)
    return errors(out["u"], tr.u)


@pytest.mark.parametrize("precision,tol", [("double", 1e-12), ("float", 1e-4)])
def test_terminal_cost_in_generated_c(tmp_path, precision, tol):
    tuning = dataclasses.replace(ONBOARD, Np=25)
    plain = delphin2_controller(tuning)
    settings = dataclasses.replace(plain.settings, terminal_weight="riccati")
    ctrl = delphin2_controller(tuning)
    ctrl = mc.MPCController(
        ctrl.plant,
        settings,
        ctrl.constraints,
        backend="hildreth",
        backend_settings=ctrl.backend.settings,
        fallback=ctrl.fallback,
        u0=ctrl.initial_input,
    )
    abs_err, rel_err = _c_roundtrip(tmp_path, ctrl, precision)
    assert (abs_err if precision == "double" else rel_err) <= tol, (abs_err, rel_err)


@pytest.mark.parametrize("precision,tol", [("double", 1e-12), ("float", 1e-4)])
def test_hard_output_constraints_in_generated_c(tmp_path, precision, tol):
    base = delphin2_controller(PAPER_FIG2)
    ceiling = mc.OutputConstraints(y_min=[-np.inf, -np.inf], y_max=[0.9, np.inf], horizon=5)
    ctrl = mc.MPCController(
        base.plant,
        base.settings,
        base.constraints,
        backend="hildreth",
        backend_settings=base.backend.settings,
        fallback=base.fallback,
        u0=base.initial_input,
        output_constraints=ceiling,
    )
    abs_err, rel_err = _c_roundtrip(tmp_path, ctrl, precision)
    assert (abs_err if precision == "double" else rel_err) <= tol, (abs_err, rel_err)


@pytest.mark.parametrize("precision,tol", [("double", 1e-12), ("float", 1e-4)])
@pytest.mark.parametrize("param", [dict(move_blocks=(2, 2, 4)), dict(laguerre=(0.5, 3))])
def test_parameterised_controllers_in_generated_c(tmp_path, param, precision, tol):
    base = delphin2_controller(PAPER_FIG2)
    ctrl = mc.MPCController(
        base.plant,
        dataclasses.replace(base.settings, **param),
        base.constraints,
        backend="hildreth",
        backend_settings=base.backend.settings,
        fallback=base.fallback,
        u0=base.initial_input,
    )
    abs_err, rel_err = _c_roundtrip(tmp_path, ctrl, precision)
    assert (abs_err if precision == "double" else rel_err) <= tol, (abs_err, rel_err)


def test_parameterised_controllers_are_refused_by_the_osqp_variant(tmp_path):
    base = delphin2_controller(PAPER_FIG2)
    settings = dataclasses.replace(base.settings, laguerre=(0.5, 3), formulation="sparse")
    ctrl = mc.MPCController(base.plant, settings, base.constraints, backend="osqp")
    with pytest.raises(CodegenError, match="not supported by variant 'osqp'"):
        generate(ctrl, tmp_path / "c", variant="osqp")


def test_make_backend_sees_the_reduced_rows():
    c = _ctrl(dataclasses.replace(BASE, move_blocks=(3, 3), constrained_moves=None))
    M = c.formulation.constraints.M
    assert not np.any(np.all(M == 0, axis=1))
    g = c.formulation.constraints
    keys = {(M[i].tobytes(), g.gamma0[i], g.Gamma[i].tobytes()) for i in range(M.shape[0])}
    assert len(keys) == M.shape[0]
    make_backend("hildreth", c.formulation.template())
