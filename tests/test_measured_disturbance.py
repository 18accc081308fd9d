"""Measured disturbances: neutral anchors, prediction, feed-forward rejection, every backend, C."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import settings_for

import mpc_casadi as mc
from mpc_casadi.codegen import generate
from mpc_casadi.core.errors import CodegenError, DimensionError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.solvers import make_backend

# the two-mass system of test_linear_features, with a third input: a load force on mass 1
_A = np.array([[0, 1, 0, 0], [-2.0, -0.2, 1.0, 0], [0, 0, 0, 1], [1.0, 0, -1.5, -0.1]], dtype=float)
_B = np.array([[0, 0, 0], [1.0, 0, 0.7], [0, 0, 0], [0, 0.5, 0]])
_C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
FULL = mc.LinearModel(_A, _B, _C, input_names=("f1", "f2", "load")).discretize(0.1)
PLANT, BD = mc.split_inputs(FULL, ["load"])
LIMITS = mc.InputConstraints(u_min=[-1.0, -1.0], u_max=[1.0, 1.0], du_min=-0.3, du_max=0.3)
BASE = mc.MPCSettings(Np=20, Nc=6, du_weight=0.5, output_weight=[1.0, 2.0])
R = np.array([0.2, 0.1])


def _ctrl(settings=BASE, backend=None, **kw):
    if backend is None:
        backend = "hildreth" if settings.formulation == "condensed" else "qpsolvers:clarabel"
    return mc.MPCController(PLANT, settings, LIMITS, backend=backend, **kw)


def _loop(ctrl, d_of_k, steps=100, feed=True, Bd=BD):
    """Closed loop on the linear plant driven by the disturbance ``d_of_k``."""
    x = np.zeros(PLANT.nx)
    us, ys = [], []
    for k in range(steps):
        d = np.array([d_of_k(k)])
        y = PLANT.C @ x
        u = ctrl.make_step(y, R, d if feed else None)
        x = PLANT.A @ x + PLANT.B @ u + Bd @ d
        us.append(u)
        ys.append(y)
    return np.array(us), np.array(ys)


def _step(k):
    return 0.0 if k < 40 else 0.3


def test_split_inputs_carries_names_and_columns():
    assert PLANT.input_names == ("f1", "f2") and PLANT.nu == 2
    np.testing.assert_array_equal(BD[:, 0], FULL.B[:, 2])
    np.testing.assert_array_equal(PLANT.B, FULL.B[:, :2])
    by_index, bd2 = mc.split_inputs(FULL, 2)
    np.testing.assert_array_equal(bd2, BD)
    assert by_index.input_names == ("f1", "f2")
    for bad in (["wind"], [3], [0, 0], [0, 1, 2], [1.5]):
        with pytest.raises(ValidationError):
            mc.split_inputs(FULL, bad)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_zero_disturbance_matrix_is_todays_controller(formulation):
    settings = dataclasses.replace(BASE, formulation=formulation)
    old, new = _ctrl(settings), _ctrl(settings, measured_disturbance=np.zeros((4, 1)))
    x, u = np.arange(1.0, 7.0) / 7, np.array([0.1, -0.2])
    p_old = old.formulation.problem(x, R, u)
    p_new = new.formulation.problem(x, R, u, np.array([0.7]))
    for key in ("P", "q", "G", "h", "A", "b"):
        a, b = getattr(p_old, key), getattr(p_new, key)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-12)
    u_old, _ = _loop(old, _step, feed=False)
    u_new, _ = _loop(new, _step)
    assert old.counters.qp == 100
    np.testing.assert_allclose(u_new, u_old, rtol=0, atol=1e-12)


def test_constant_disturbance_is_todays_controller():
    """d ≡ constant: Δd = 0 at every step, so the feed-forward adds nothing."""
    old, new = _ctrl(), _ctrl(measured_disturbance=BD)
    u_old, _ = _loop(old, lambda k: 0.25, feed=False)
    u_new, _ = _loop(new, lambda k: 0.25)
    assert old.counters.qp == 100
    np.testing.assert_allclose(u_new, u_old, rtol=0, atol=1e-12)


def _explicit_prediction(aug, Bda, x, theta_du, dd, Np, Nc):
    """y(k+1) … y(k+Np) by simulating the augmented model step by step."""
    nu = aug.nu
    ys = []
    for i in range(Np):
        du = theta_du[i * nu : (i + 1) * nu] if i < Nc else np.zeros(nu)
        x = aug.A @ x + aug.B @ du + (Bda @ dd if i == 0 else 0.0)
        ys.append(aug.C @ x)
    return np.array(ys)


def test_output_rows_see_the_disturbance_prediction():
    """Hard and soft output rows read ``y_pred − y_max`` with Δd fed forward (and -ε)."""
    hard = mc.OutputConstraints(y_min=[-0.3, -np.inf], y_max=[0.25, 0.05], horizon=8)
    soft = mc.SoftOutputConstraints(y_min=[-np.inf, -0.4], y_max=[0.3, np.inf], horizon=6)
    c = _ctrl(output_constraints=(soft, hard), measured_disturbance=BD)
    f = c.formulation
    rng = np.random.default_rng(1)
    x, dd, u_prev = rng.normal(size=6) * 0.2, np.array([0.8]), np.zeros(2)
    z = np.concatenate([rng.normal(size=f.n_du) * 0.1, np.zeros(f.n_slack)])
    y = _explicit_prediction(f.augmented, f.Bd_aug, x, z[: f.n_du], dd, BASE.Np, BASE.Nc)
    h = f.vectors(x, R, u_prev, dd)["h"]
    lhs = f.constraints.M @ z - h  # = y_pred − limit (max rows) or limit − y_pred (min rows)
    checked = 0
    for row, label in enumerate(f.constraints.labels):
        if not label.startswith("y"):
            continue
        j, i = int(label[1]), int(label.split("[")[1].split("]")[0]) - 1
        lims = hard if "eps" not in label else soft
        expect = y[i, j] - lims.y_max[j] if "<=" in label else lims.y_min[j] - y[i, j]
        assert lhs[row] == pytest.approx(expect, abs=1e-12), label
        checked += 1
    assert checked == 8 * 3 + 6 * 2
    # and the cost: q is the gradient of ½ Σ q_y (y − r)² at ΔU = 0 with the Δd response
    q = f.vectors(x, R, u_prev, dd)["q"][: f.n_du]
    y0 = _explicit_prediction(f.augmented, f.Bd_aug, x, np.zeros(f.n_du), dd, BASE.Np, BASE.Nc)
    grad = f.Phi.T @ (np.tile([1.0, 2.0], BASE.Np) * (y0 - R).reshape(-1))
    np.testing.assert_allclose(q, grad, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_feed_forward_rejects_a_disturbance_step_faster(formulation):
    settings = dataclasses.replace(BASE, formulation=formulation)
    ff, fb = _ctrl(settings, measured_disturbance=BD), _ctrl(settings)
    _, y_ff = _loop(ff, _step, 120)
    _, y_fb = _loop(fb, _step, 120, feed=False)
    assert ff.counters.qp == fb.counters.qp == 120
    dev_ff = np.abs(y_ff[40:, 0] - R[0]).max()
    dev_fb = np.abs(y_fb[40:, 0] - R[0]).max()
    assert dev_ff < 0.3 * dev_fb, (dev_ff, dev_fb)
    np.testing.assert_allclose(y_ff[-1], R, atol=1e-4)  # still offset-free


def test_condensed_equals_sparse_with_a_disturbance_move():
    hard = mc.OutputConstraints(y_min=[-np.inf, -np.inf], y_max=[0.22, np.inf], horizon=10)
    settings = dataclasses.replace(BASE, terminal_weight="riccati")
    kw = {"output_constraints": hard, "measured_disturbance": BD}
    cond = _ctrl(settings, backend="qpsolvers:quadprog", **kw)
    sparse = _ctrl(dataclasses.replace(settings, formulation="sparse"), **kw)
    rng = np.random.default_rng(4)
    for _ in range(4):
        x, dd = rng.normal(size=6) * 0.02, rng.normal(size=1) * 0.3
        u_prev = rng.uniform(-0.3, 0.3, size=2)
        plans = []
        for c, solver in ((cond, "qpsolvers:quadprog"), (sparse, "qpsolvers:clarabel")):
            sol = make_backend(solver, c.formulation.problem(x, R, u_prev, dd)).solve()
            assert sol.status is SolverStatus.SOLVED
            plans.append(c.formulation.delta_u(sol.x))
        np.testing.assert_allclose(plans[1], plans[0], atol=5e-5)  # Clarabel's accuracy
        blind = make_backend("qpsolvers:clarabel", sparse.formulation.problem(x, R, u_prev)).solve()
        assert np.abs(sparse.formulation.delta_u(blind.x) - plans[0]).max() > 1e-3
    _, y_c = _loop(cond, _step, 80)
    _, y_s = _loop(sparse, _step, 80)
    np.testing.assert_allclose(y_s, y_c, atol=1e-6)


def test_disturbance_every_backend_agrees(backend_name):
    s = settings_for(backend_name)
    ceiling = mc.OutputConstraints(y_min=[-0.2, -np.inf], y_max=[0.15, 0.05], horizon=10)
    c = _ctrl(backend=backend_name, backend_settings=s, output_constraints=ceiling,
              measured_disturbance=BD)
    ref = _ctrl(backend="qpsolvers:quadprog", output_constraints=ceiling, measured_disturbance=BD)
    x, u_prev, dd = np.full(6, 0.01), np.zeros(2), np.array([0.4])
    for ctrl in (c, ref):
        ctrl.backend.update(**ctrl.formulation.vectors(x, R, u_prev, dd))
    sa, sb = c.backend.solve(), ref.backend.solve()
    assert sb.status is SolverStatus.SOLVED
    free = ref.formulation.vectors(x, R, u_prev)
    ref.backend.update(**free)
    assert np.abs(ref.backend.solve().x[:2] - sb.x[:2]).max() > 1e-3  # Δd changes the answer
    if sa.status is SolverStatus.SOLVED:
        np.testing.assert_allclose(sa.x[:2], sb.x[:2], atol=2e-4)


def test_disturbance_input_checks():
    with pytest.raises(DimensionError, match="measured_disturbance"):
        _ctrl(measured_disturbance=np.zeros((3, 1)))
    with pytest.raises(ValidationError, match="measured disturbance"):
        _ctrl().make_step([0.0, 0.0], R, [0.1])
    c = _ctrl(measured_disturbance=BD)
    with pytest.raises(DimensionError, match="d must be a vector of length 1"):
        c.make_step([0.0, 0.0], R, [0.1, 0.2])
    c.make_step([0.0, 0.0], R, [0.1])
    c.make_step([0.0, 0.0], R, [np.nan])  # "hold": no move, flagged
    assert c.counters.invalid_disturbance == 1 and c.counters.qp == 2
    strict = _ctrl(measured_disturbance=BD, fallback=mc.FallbackSettings(on_invalid_input="raise"))
    with pytest.raises(ValidationError, match="d contains NaN"):
        strict.make_step([0.0, 0.0], R, [np.nan])


def test_observer_time_update_adds_the_disturbance_move():
    c = _ctrl(measured_disturbance=BD)
    c.make_step([0.0, 0.0], R, [0.0])
    x_before = c.observer.x_hat.copy()
    ref = _ctrl()
    ref.make_step([0.0, 0.0], R)
    np.testing.assert_array_equal(x_before, ref.observer.x_hat)
    u = c.make_step([0.0, 0.0], R, [0.5])
    u_ref_prev = ref.u
    ref.make_step([0.0, 0.0], R)  # same measurement, but the controllers now differ in Δu
    aug = c.formulation.augmented
    expected = aug.A @ x_before + aug.B @ (u - u_ref_prev) + c.formulation.Bd_aug @ [0.5]
    expected += c.observer.L @ (np.zeros(2) - aug.C @ x_before)
    np.testing.assert_allclose(c.observer.x_hat, expected, atol=1e-14)


def _c_trace(ctrl, steps=200):
    """Python closed loop with disturbance steps, a NaN disturbance sample and a d-less step."""
    x = np.zeros(PLANT.nx)
    rows = []
    for k in range(steps):
        d_true = np.array([0.0 if k < 40 else (0.3 if k < 120 else -0.2)])
        d_meas = None if k == 70 else (np.array([np.nan]) if k == 90 else d_true)
        y = PLANT.C @ x
        u = ctrl.make_step(y, R, d_meas)
        rows.append((y, d_meas, u))
        x = PLANT.A @ x + PLANT.B @ u + BD @ d_true
    return rows


# double: the ceiling is active (below the set-point), so the Gd rows matter. float: an active
# ceiling makes float Hildreth differ by ~2e-4 with or without a disturbance (iteration limit),
# so float runs with the ceiling just above the set-point (rows and Gd exported, inactive).
@pytest.mark.parametrize("precision,tol,y_max", [("double", 1e-12, 0.19), ("float", 1e-4, 0.21)])
def test_measured_disturbance_in_generated_c(tmp_path, precision, tol, y_max):
    from mpc_casadi.codegen import CompiledController, build_shared

    ceiling = mc.OutputConstraints(y_min=[-np.inf, -np.inf], y_max=[y_max, np.inf], horizon=8)
    ctrl = _ctrl(measured_disturbance=BD, output_constraints=ceiling)
    rows = _c_trace(ctrl)
    assert ctrl.counters.qp == 200 and ctrl.counters.invalid_disturbance == 1
    res = generate(ctrl, tmp_path / precision, precision=precision)
    assert res.dims["nd"] == 1
    cc = CompiledController(res, build_shared(res))
    u_c = np.array([cc.make_step(y, R, d) for y, d, _ in rows])
    u_py = np.array([u for *_, u in rows])
    err = np.abs(u_c - u_py).max()
    assert err <= tol, err  # |u| ≤ 1: the float bound is relative to the input range
    with pytest.raises(DimensionError):
        cc.make_step(rows[0][0], R, [0.1, 0.2])


def test_generated_c_without_disturbance_refuses_d(tmp_path):
    from mpc_casadi.codegen import CompiledController, build_shared

    res = generate(_ctrl(), tmp_path / "c")
    assert res.dims["nd"] == 0
    cc = CompiledController(res, build_shared(res))
    with pytest.raises(ValidationError, match="without a measured disturbance"):
        cc.make_step([0.0, 0.0], R, [0.1])


def test_osqp_variant_refuses_a_measured_disturbance(tmp_path):
    c = _ctrl(dataclasses.replace(BASE, formulation="sparse"), backend="osqp",
              measured_disturbance=BD)
    with pytest.raises(CodegenError, match="measured disturbances"):
        generate(c, tmp_path / "c", variant="osqp")
