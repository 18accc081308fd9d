"""Moving horizon estimation: KF anchor, bounds, IPOPT = SQP, parameters, bad input."""

import casadi as ca
import numpy as np
import pytest

from mpc_casadi.core.dynamics import DiscreteModel
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.estimation.ekf import DisturbanceEKF
from mpc_casadi.estimation.mhe import MovingHorizonEstimator
from mpc_casadi.estimation.mhe_settings import MHESettings

A = np.array([[1.0, 0.1, 0.0], [0.0, 0.95, 0.1], [0.0, -0.2, 0.9]])
B = np.array([[0.0], [0.1], [0.05]])
C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
Q = np.diag([1e-3, 2e-3, 1e-3])
R = np.diag([1e-2, 2e-2])
P0 = 0.5 * np.eye(3)


def linear_model() -> DiscreteModel:
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u", 1)
    F = ca.Function("F", [x, u], [ca.DM(A) @ x + ca.DM(B) @ u])
    g = ca.Function("g", [x], [ca.DM(C) @ x])
    return DiscreteModel(F, g, 0.1)


def linear_data(steps: int = 25, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.array([0.3, 0.0, -0.2])
    X, Y, U = [], [], []
    for k in range(steps):
        X.append(x)
        Y.append(C @ x + rng.normal(0.0, 0.1, 2))
        u = np.array([np.sin(0.3 * k)])
        U.append(u)
        x = A @ x + B @ u + rng.normal(0.0, 0.03, 3)
    return np.array(X), np.array(Y), np.array(U)


def run(est, Y, U):
    return np.array([est.make_step(Y[k], U[k - 1] if k else None) for k in range(len(Y))])


def run_ekf(ekf, Y, U):
    out = []
    for k in range(len(Y)):
        if k:
            ekf.predict(U[k - 1])
        out.append(ekf.correct(Y[k]))
    return np.array(out)


@pytest.mark.parametrize("solver", ["sqp", "rti", "ipopt"])
@pytest.mark.parametrize("kind", ["none", "output"])
def test_linear_mhe_is_the_kalman_filter(solver, kind):
    """No bounds, Gaussian weights, EKF arrival cost: MHE = KF at every step (growing window,
    then sliding)."""
    _, Y, U = linear_data()
    model = linear_model()
    nd = 0 if kind == "none" else 2
    Qz = np.diag(np.r_[np.diag(Q), np.full(nd, 1e-4)])
    P0z = np.diag(np.r_[np.diag(P0), np.full(nd, 1.0)])
    kw = {"Q": Qz, "R": R, "P0": P0z, "x0": [0.1, 0.0, 0.0]}
    mhe = MovingHorizonEstimator(
        model, 0.1, kind, settings=MHESettings(window=6, solver=solver, tol=1e-12), **kw
    )
    Zm = run(mhe, Y, U)
    Zk = run_ekf(DisturbanceEKF(model, 0.1, kind, **kw), Y, U)
    assert mhe.window_length == 6
    assert np.max(np.abs(Zm - Zk)) < 1e-8
    assert mhe.counters["solution"] == len(Y)


def test_bounds_are_respected_where_the_kf_violates_them():
    _, Y, U = linear_data(30, seed=3)
    model = linear_model()
    kw = {"Q": Q, "R": R, "P0": P0}
    Zk = run_ekf(DisturbanceEKF(model, 0.1, "none", **kw), Y, U)
    lo = np.array([-np.inf, -np.inf, -0.05])
    assert Zk[:, 2].min() < lo[2] - 0.02  # the bound matters
    for solver in ("sqp", "ipopt"):
        mhe = MovingHorizonEstimator(
            model, 0.1, "none", settings=MHESettings(window=5, solver=solver),
            state_bounds=(lo, np.inf), **kw,
        )
        Zm = run(mhe, Y, U)
        assert Zm[:, 2].min() >= lo[2] - 1e-7
        assert np.all(mhe.window_estimates[:, 2] >= lo[2] - 1e-7)


def pendulum() -> Model:
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -9.81 * ca.sin(x[0]) - 0.3 * x[1] + u[0])
    return Model(x, u, rhs, ca.vertcat(ca.sin(x[0]), x[1]))


def test_ipopt_and_sqp_agree_on_a_nonlinear_model():
    model = pendulum()
    rng = np.random.default_rng(1)
    x = np.array([0.8, 0.0])
    est = {
        s: MovingHorizonEstimator(
            model, 0.05, "none", Q=[1e-4, 1e-3], R=[1e-3, 1e-2], P0=[0.5, 0.5],
            x0=[0.2, 0.0], settings=MHESettings(window=8, solver=s, tol=1e-10, max_iter=50),
            state_bounds=([-np.inf, -2.0], [np.inf, 2.0]),
        )
        for s in ("sqp", "ipopt")
    }
    plant = DiscreteModel.from_model(model, 0.05, 4)
    u_prev = None
    diffs = []
    for k in range(30):
        y = plant.output(x) + rng.normal(0.0, [0.03, 0.1])
        z = {s: e.make_step(y, u_prev) for s, e in est.items()}
        diffs.append(np.max(np.abs(z["sqp"] - z["ipopt"])))
        u_prev = np.array([np.cos(0.2 * k)])
        x = plant.step(x, u_prev)
    assert max(diffs) < 1e-6
    assert est["sqp"].log[-1].status.value == "solved"
    assert abs(est["sqp"].log[-1].cost - est["ipopt"].log[-1].cost) < 1e-8


def test_constant_parameter_as_a_noise_free_state_converges():
    """Augmented-state formulation: the unknown stiffness k is a state with k̇ = 0 and zero
    process noise; the MHE recovers it from position measurements."""
    x = ca.SX.sym("x", 3)  # position, velocity, stiffness
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -x[2] * x[0] - 0.2 * x[1] + u[0], 0.0)
    model = Model(x, u, rhs, x[:1])
    plant = DiscreteModel.from_model(model, 0.1, 4)
    rng = np.random.default_rng(2)
    xt = np.array([1.0, 0.0, 4.0])
    for solver in ("rti", "ipopt"):
        mhe = MovingHorizonEstimator(
            model, 0.1, "none", Q=[1e-6, 1e-6, 0.0], R=[1e-4], P0=[0.1, 0.1, 4.0],
            x0=[1.0, 0.0, 2.0], settings=MHESettings(window=15, solver=solver),
            state_bounds=([-np.inf, -np.inf, 0.5], [np.inf, np.inf, 10.0]),
        )
        xs, u_prev = xt.copy(), None
        for k in range(60):
            y = plant.output(xs) + rng.normal(0.0, 0.01, 1)
            z = mhe.make_step(y, u_prev)
            u_prev = np.array([0.5 * np.sin(0.5 * k)])
            xs = plant.step(xs, u_prev)
        assert abs(z[2] - 4.0) < 0.1, (solver, z)


def test_bad_input_is_typed_and_nan_is_skipped():
    model = linear_model()
    mhe = MovingHorizonEstimator(model, 0.1, "none", Q=Q, R=R, P0=P0)
    with pytest.raises(DimensionError):
        mhe.make_step(np.zeros(3))
    with pytest.raises(DimensionError):
        MovingHorizonEstimator(model, 0.1, "none", Q=np.eye(2))
    with pytest.raises(ValidationError):
        MovingHorizonEstimator(model, 0.1, "none", R=np.zeros((2, 2)))
    with pytest.raises(ValidationError):
        MovingHorizonEstimator(model, 0.1, "none", state_bounds=([1.0] * 3, [0.0] * 3))
    with pytest.raises(ValidationError):
        MHESettings(solver="newton")
    with pytest.raises(ValidationError):
        MHESettings(window=-1)
    with pytest.raises(ValidationError):
        MHESettings(accept=("fine",))
    with pytest.raises(ValidationError):
        MovingHorizonEstimator(model, 0.1, "none", settings={"window": 3})
    # NaN: skipped (weight 0) and flagged; the estimate is the KF's with that sample missing
    _, Y, U = linear_data(12)
    Y[5, 1] = np.nan
    z = run(mhe, Y, U)
    assert np.isfinite(z).all()
    assert mhe.counters["invalid_measurement"] == 1
    assert not mhe.log[5].measurement_ok
    ekf = DisturbanceEKF(model, 0.1, "none", Q=Q, R=R, P0=P0)
    zk = []
    for k in range(len(Y)):
        if k:
            ekf.predict(U[k - 1])
        zk.append(ekf.correct(None if k == 5 else Y[k]))
    assert np.max(np.abs(z - np.array(zk))) < 1e-8


def test_unaccepted_answer_falls_back_to_the_prediction():
    model = linear_model()
    mhe = MovingHorizonEstimator(
        model, 0.1, "none", Q=Q, R=R, P0=P0, x0=[0.1, 0.2, 0.3],
        settings=MHESettings(accept=("primal_infeasible",)),
    )
    z0 = mhe.make_step(np.array([1.0, 1.0]))
    np.testing.assert_allclose(z0, [0.1, 0.2, 0.3])  # the prior, not the answer
    u = np.array([0.5])
    z1 = mhe.make_step(np.array([1.0, 1.0]), u)
    np.testing.assert_allclose(z1, A @ z0 + B @ u, atol=1e-12)
    assert mhe.counters["prediction"] == 2 and mhe.log[-1].source == "prediction"
    assert len(mhe.to_frame()) == 2
    assert "MovingHorizonEstimator" in repr(mhe)


def test_nmpc_with_mhe_equals_nmpc_with_ekf_on_a_linear_model():
    from mpc_casadi.nmpc import NMPCController, NMPCSettings

    model = linear_model()
    settings = NMPCSettings(Np=8, dt=0.1, output_weight=1.0, du_weight=0.1, solver="rti")
    kw = {"Q": np.diag(np.r_[np.diag(Q), 1e-4, 1e-4]), "R": R,
          "P0": np.diag(np.r_[np.diag(P0), 1.0, 1.0])}
    ekf = DisturbanceEKF(model, 0.1, "output", **kw)
    mhe = MovingHorizonEstimator(model, 0.1, "output", settings=MHESettings(window=4), **kw)
    ctrls = [NMPCController(model, settings, x0=np.zeros(3), estimator=e) for e in (ekf, mhe)]
    _, Y, _ = linear_data(15)
    r = np.array([0.5, 0.0])
    for k in range(len(Y)):
        u = [c.make_step(Y[k], r) for c in ctrls]
        assert np.max(np.abs(u[0] - u[1])) < 1e-7
    assert ctrls[1].estimator is mhe and mhe.window_length == 4
    slow = MovingHorizonEstimator(model, 0.2, "output")
    with pytest.raises(ValidationError):
        NMPCController(model, settings, x0=np.zeros(3), estimator=slow)


def spring(p_nominal: float = 2.0) -> Model:
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    k = ca.SX.sym("k", 1)
    rhs = ca.vertcat(x[1], -k[0] * x[0] - 0.2 * x[1] + u[0])
    return Model(x, u, rhs, x[:1], p=k, p_nominal=[p_nominal])


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_model_parameters_are_estimated_within_bounds(solver):
    model = spring()
    plant = DiscreteModel.from_model(model, 0.1, 4)
    rng = np.random.default_rng(2)
    mhe = MovingHorizonEstimator(
        model, 0.1, "none", Q=[1e-6, 1e-6], R=[1e-4], P0=[0.1, 0.1], x0=[1.0, 0.0],
        settings=MHESettings(window=15, solver=solver), estimate_parameters=True,
        parameter_covariance=[4.0], parameter_bounds=([0.5], [4.5]),
    )
    assert mhe.n_p == 1 and np.allclose(mhe.p_hat, [2.0])
    xs, u_prev, p_hist = np.array([1.0, 0.0]), None, []
    for k in range(50):
        y = plant.output(xs, [4.0]) + rng.normal(0.0, 0.01, 1)
        z = mhe.make_step(y, u_prev)
        p_hist.append(mhe.p_hat[0])
        u_prev = np.array([0.5 * np.sin(0.5 * k)])
        xs = plant.step(xs, u_prev, [4.0])
    assert z.shape == (2,)
    assert abs(p_hist[-1] - 4.0) < 0.1
    assert max(p_hist) <= 4.5 + 1e-7 and min(p_hist) >= 0.5 - 1e-7
    mhe.set_parameters([1.0])  # validated only: the parameter is estimated
    assert abs(mhe.p[0] - p_hist[-1]) < 1e-12
    with pytest.raises(DimensionError):
        mhe.set_parameters([1.0, 2.0])
    with pytest.raises(ValidationError):
        mhe.predict([0.0], p=[np.nan])


def test_given_parameters_equal_the_ekf_with_the_same_values():
    """A linear-in-x model whose parameter changes per step (given, not estimated): KF anchor."""
    model = spring()
    kw = {"Q": [1e-4, 1e-4], "R": [1e-3], "P0": [0.2, 0.2], "x0": [0.5, 0.0]}
    mhe = MovingHorizonEstimator(model, 0.1, "none", settings=MHESettings(window=5), **kw)
    ekf = DisturbanceEKF(model, 0.1, "none", **kw)
    rng = np.random.default_rng(4)
    diffs = []
    for k in range(20):
        p = [1.5 + np.sin(0.2 * k)]
        y = rng.normal(0.0, 0.05, 1)
        if k:
            mhe.predict([0.3], p=p)
            ekf.predict([0.3], p)
        diffs.append(np.max(np.abs(mhe.correct(y) - ekf.correct(y))))
    assert max(diffs) < 1e-8
    with pytest.raises(ValidationError):
        MovingHorizonEstimator(linear_model(), 0.1, "none", estimate_parameters=True)


def test_nmpc_with_mhe_on_a_parametric_model_equals_the_ekf():
    """The controller passes its parameter values to the estimator (set_parameters, predict)."""
    from mpc_casadi.nmpc import NMPCController, NMPCSettings

    model = spring()
    settings = NMPCSettings(Np=6, dt=0.1, output_weight=1.0, du_weight=0.1, solver="rti")
    kw = {"Q": [1e-4, 1e-4, 1e-3], "R": [1e-3], "P0": [0.2, 0.2, 1.0]}
    ests = [DisturbanceEKF(model, 0.1, "output", **kw),
            MovingHorizonEstimator(model, 0.1, "output", settings=MHESettings(window=3), **kw)]
    ctrls = [NMPCController(model, settings, x0=np.zeros(2), estimator=e) for e in ests]
    rng = np.random.default_rng(5)
    for k in range(10):
        y, p = rng.normal(0.0, 0.05, 1), [1.5 + 0.5 * np.sin(0.3 * k)]
        u = [c.make_step(y, np.array([0.2]), p=p) for c in ctrls]
        assert np.max(np.abs(u[0] - u[1])) < 1e-7
    np.testing.assert_allclose(ests[1].p, ests[0].p)


@pytest.mark.parametrize("rule", ["smoothed", "fixed"])
def test_other_arrival_updates_track_the_state(rule):
    """The smoothed and fixed arrival costs are not the KF, but estimate as well (RMS ≤ 1.5×)."""
    X, Y, U = linear_data(40, seed=6)
    model = linear_model()
    kw = {"Q": Q, "R": R, "P0": P0}
    mhe = MovingHorizonEstimator(model, 0.1, "none", settings=MHESettings(window=5,
                                 arrival_update=rule), **kw)
    Zm = run(mhe, Y, U)
    Zk = run_ekf(DisturbanceEKF(model, 0.1, "none", **kw), Y, U)
    assert np.max(np.abs(Zm - Zk)) > 1e-6  # a different estimator
    rms_m = np.sqrt(np.mean((Zm - X) ** 2))
    rms_k = np.sqrt(np.mean((Zk - X) ** 2))
    assert rms_m <= 1.5 * rms_k
    if rule == "fixed":
        np.testing.assert_allclose(mhe.P, P0)
