"""Tests of the Delphin2 depth/pitch model, its parameters, linearisations and actuator map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpc_casadi import LinearModel, Model
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.delphin2 import (
    LINEAR_VARIANTS,
    Delphin2Parameters,
    cos_approximation_error,
    delphin2_controller_model,
    delphin2_linear,
    delphin2_model,
    hover_trim,
    max_thrust,
    rpm_to_thrust,
    surface_projection,
    thrust_to_rpm,
)

P = Delphin2Parameters()


def f(model: Model, x, u) -> np.ndarray:
    return np.array(model.f(x, u)).reshape(-1)


# --------------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------------


def test_parameter_values_and_derived():
    assert (P.m, P.M, P.I, P.BG, P.g, P.B) == (55.0, 167.5, 70.0, 0.011, 9.81, -5.0)
    assert (P.xT0, P.xT1, P.k_d, P.k_p) == (-0.55, 0.49, 8.0, 1.21)
    assert (P.c_z, P.c_theta, P.d_z_plant, P.d_theta_plant) == (304.5, 449.0, 20.0, 10.0)
    assert (P.T_T, P.K_T, P.D, P.speed_factor, P.rpm_max, P.rho) == (
        0.43, 0.46, 0.070, 1.13, 2300.0, 1000.0,
    )
    assert P.G == pytest.approx(0.011 * 55.0 * 9.81)
    assert P.G == pytest.approx(5.94, abs=0.01)
    assert P.pitch_natural_period == pytest.approx(21.6, abs=0.05)
    assert P.pitch_damping_ratio == pytest.approx(0.03, abs=0.001)
    # the damping coefficients are the stated multiples of ½ρV^(2/3)
    q = 0.5 * P.rho * P.drag_reference_area
    assert P.k_d == pytest.approx(0.0862 * q, rel=2e-3)
    assert P.c_z == pytest.approx(3.28 * q, rel=2e-3)


def test_parameters_frozen_and_with_changes():
    with pytest.raises(AttributeError):
        P.M = 1.0  # type: ignore[misc]
    q = P.with_changes(I=50.0, B=-6.0)
    assert (q.I, q.B, q.M) == (50.0, -6.0, P.M)
    assert P.I == 70.0
    with pytest.raises(ValidationError, match="nonsense"):
        P.with_changes(nonsense=1.0)


@pytest.mark.parametrize(
    ("field", "value"),
    [("M", 0.0), ("m", -1.0), ("I", -70.0), ("T_T", 0.0), ("K_T", -0.1), ("D", 0.0),
     ("rho", -1.0), ("c_z", -1.0), ("k_p", -0.5), ("xT0", 0.55), ("xT1", -0.49),
     ("BG", -0.011), ("M", math.nan), ("I", math.inf), ("rpm_max", 100.0)],
)
def test_parameter_validation_names_field(field, value):
    with pytest.raises(ValidationError) as err:
        Delphin2Parameters(**{field: value})
    msg = str(err.value)
    assert field in msg
    if field != "rpm_max":
        assert repr(value) in msg or str(value) in msg


def test_parameter_validation_rejects_non_numbers():
    with pytest.raises(ValidationError, match="M"):
        Delphin2Parameters(M="heavy")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# nonlinear model
# --------------------------------------------------------------------------------------------


def test_model_shapes_and_labels():
    m6 = delphin2_model()
    assert (m6.nx, m6.nu, m6.ny) == (6, 2, 2)
    assert m6.state_names == ("Z", "Zdot", "theta", "thetadot", "T0act", "T1act")
    assert m6.state_units == ("m", "m/s", "rad", "rad/s", "N", "N")
    assert m6.input_names == ("T0demand", "T1demand")
    assert m6.output_names == ("Z", "theta")
    m4 = delphin2_model(thruster_lag=False)
    assert (m4.nx, m4.nu, m4.ny) == (4, 2, 2)
    assert m4.state_names == ("Z", "Zdot", "theta", "thetadot")
    np.testing.assert_allclose(m6.output([1.2, 0.1, 0.3, 0.0, 1.0, 2.0]), [1.2, 0.3])


def test_equations_hand_computed_6_state():
    model = delphin2_model()
    # state 1: moving down and pitching nose-up
    x = np.array([1.0, 0.2, 0.1, 0.05, 3.0, 2.0])
    u = np.array([4.0, 1.0])
    heave = (5.0 * math.cos(0.1) - 5.0 - 304.5 * 0.2 * 0.2) / 167.5
    pitch = (3.0 * -0.55 + 2.0 * 0.49 - 0.011 * 55 * 9.81 * math.sin(0.1) - 449 * 0.05**2) / 70
    expected = [0.2, heave, 0.05, pitch, (4.0 - 3.0) / 0.43, (1.0 - 2.0) / 0.43]
    np.testing.assert_allclose(f(model, x, u), expected, rtol=1e-12)
    # state 2: rising and pitching nose-down — drag must oppose the motion (sign of Ż|Ż|)
    x = np.array([0.5, -0.3, -0.2, -0.1, 1.0, 6.0])
    heave = (7.0 * math.cos(-0.2) - 5.0 + 304.5 * 0.09) / 167.5
    pitch = (1.0 * -0.55 + 6.0 * 0.49 + 5.935050 * math.sin(0.2) + 449 * 0.01) / 70
    res = f(model, x, u)
    np.testing.assert_allclose(res[:4], [-0.3, heave, -0.1, pitch], rtol=1e-6)


def test_equations_plant_damping_and_no_lag():
    x = np.array([1.0, 0.2, 0.1, 0.05])
    u = np.array([3.0, 2.0])
    m4 = delphin2_model(thruster_lag=False)
    m4d = delphin2_model(thruster_lag=False, plant_damping=True)
    base = f(m4, x, u)
    heave = (5.0 * math.cos(0.1) - 5.0 - 304.5 * 0.04) / 167.5
    np.testing.assert_allclose(base[1], heave, rtol=1e-12)
    damped = f(m4d, x, u)
    np.testing.assert_allclose(damped[1] - base[1], -20.0 * 0.2 / 167.5, rtol=1e-12)
    np.testing.assert_allclose(damped[3] - base[3], -10.0 * 0.05 / 70.0, rtol=1e-12)
    # 4-state inputs act directly as thrust: same as the 6-state model with Tact = u
    m6 = delphin2_model()
    np.testing.assert_allclose(f(m6, np.r_[x, u], [0.0, 0.0])[:4], base, rtol=1e-12)


def test_sign_conventions():
    model = delphin2_model(thruster_lag=False)
    x = np.zeros(4)
    # positive front thrust (down at the nose) pitches nose-down; rear thrust nose-up
    assert f(model, x, [1.0, 0.0])[3] < 0.0
    assert f(model, x, [0.0, 1.0])[3] > 0.0
    # no thrust: the vehicle floats up (Z positive down)
    assert f(model, x, [0.0, 0.0])[1] < 0.0
    # nose-up pitch gives a nose-down restoring moment
    assert f(model, [0, 0, 0.2, 0], [0.0, 0.0])[3] < 0.0


@pytest.mark.parametrize("maker", [
    lambda: delphin2_model(),
    lambda: delphin2_model(thruster_lag=False),
    lambda: delphin2_model(plant_damping=True),
    lambda: delphin2_controller_model(),
])
def test_jacobians_match_finite_differences(maker):
    model = maker()
    jac = model.jacobians()
    rng = np.random.default_rng(7)
    for _ in range(5):
        x = rng.uniform(-1.0, 1.0, model.nx)
        x[1:4:2] += np.sign(x[1:4:2]) * 0.05  # stay clear of the |v| kink at v = 0
        u = rng.uniform(0.0, 8.0, model.nu)
        A, B, _ = (np.array(m) for m in jac(x, u))
        h = 1e-6
        A_fd = np.column_stack([(f(model, x + h * e, u) - f(model, x - h * e, u)) / (2 * h)
                                for e in np.eye(model.nx)])
        B_fd = np.column_stack([(f(model, x, u + h * e) - f(model, x, u - h * e)) / (2 * h)
                                for e in np.eye(model.nu)])
        np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-8)


def test_model_rejects_bad_arguments():
    with pytest.raises(ValidationError, match="params"):
        delphin2_model({"M": 1.0})  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="thruster_lag"):
        delphin2_model(thruster_lag="yes")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# trim and linearisations
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("lag", [True, False])
def test_hover_trim_is_equilibrium(lag):
    x, u = hover_trim(P, thruster_lag=lag)
    model = delphin2_model(P, thruster_lag=lag)
    assert np.max(np.abs(f(model, x, u))) < 1e-9
    np.testing.assert_allclose(u, [5 * 0.49 / 1.04, 5 * 0.55 / 1.04], rtol=1e-9)
    np.testing.assert_allclose(u, [2.356, 2.644], atol=1e-3)
    np.testing.assert_allclose(x[:4], 0.0, atol=1e-12)
    if lag:
        np.testing.assert_allclose(x[4:], u, rtol=1e-9)


def test_hover_trim_follows_parameters():
    q = P.with_changes(B=-6.0)
    _, u = hover_trim(q, depth=2.0)
    np.testing.assert_allclose(u, [6 * 0.49 / 1.04, 6 * 0.55 / 1.04], rtol=1e-9)


def eq6(p: Delphin2Parameters, lag: bool) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (6) of the paper written out by hand (heave row divided by M)."""
    M, Iy, G, kd, kp, TT = p.M, p.I, p.BG * p.m * p.g, p.k_d, p.k_p, p.T_T
    A = np.array([
        [0, 1, 0, 0, 0, 0],
        [0, -kd / M, 0, 0, 1 / M, 1 / M],
        [0, 0, 0, 1, 0, 0],
        [0, 0, -G / Iy, -kp / Iy, p.xT0 / Iy, p.xT1 / Iy],
        [0, 0, 0, 0, -1 / TT, 0],
        [0, 0, 0, 0, 0, -1 / TT],
    ])
    B = np.array([[0, 0], [0, 0], [0, 0], [0, 0], [1 / TT, 0], [0, 1 / TT]])
    if lag:
        return A, B
    # without lag the thrusts are the inputs: the last two columns of A become B
    return A[:4, :4], A[:4, 4:]


@pytest.mark.parametrize("lag", [True, False])
@pytest.mark.parametrize("params", [P, P.with_changes(I=50.0, k_d=3.0, T_T=0.2)])
def test_paper_linearisation_equals_eq6(lag, params):
    lm = delphin2_linear(params, variant="paper", thruster_lag=lag)
    assert isinstance(lm, LinearModel)
    assert lm.dt is None
    A, B = eq6(params, lag)
    nx = 6 if lag else 4
    assert lm.A.shape == (nx, nx) and lm.B.shape == (nx, 2)
    np.testing.assert_allclose(lm.A, A, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(lm.B, B, rtol=1e-12, atol=1e-15)
    C = np.zeros((2, nx))
    C[0, 0] = C[1, 2] = 1.0
    np.testing.assert_array_equal(lm.C, C)
    assert lm.state_names[:4] == ("Z", "Zdot", "theta", "thetadot")


def test_paper_eq6_numbers():
    lm = delphin2_linear(variant="paper")
    assert lm.A[1, 1] == pytest.approx(-8.0 / 167.5)
    assert lm.A[1, 4] == pytest.approx(1 / 167.5)  # 1/M, not the paper's eq. (3) 1/I
    assert lm.A[3, 2] == pytest.approx(-5.93505 / 70.0, rel=1e-6)
    assert lm.A[3, 4] == pytest.approx(-0.55 / 70.0)
    assert lm.A[4, 4] == pytest.approx(-1 / 0.43)


@pytest.mark.parametrize("lag", [True, False])
def test_exact_linearisation_has_no_damping(lag):
    exact = delphin2_linear(variant="exact", thruster_lag=lag)
    paper = delphin2_linear(variant="paper", thruster_lag=lag)
    A, B = eq6(P.with_changes(k_d=0.0, k_p=0.0), lag)
    np.testing.assert_allclose(exact.A, A, atol=1e-14)
    np.testing.assert_allclose(exact.B, B, atol=1e-14)
    diff = paper.A - exact.A
    assert diff[1, 1] == pytest.approx(-P.k_d / P.M)
    assert diff[3, 3] == pytest.approx(-P.k_p / P.I)


def test_linear_rejects_bad_variant():
    with pytest.raises(ValidationError) as err:
        delphin2_linear(variant="wang")
    for allowed in LINEAR_VARIANTS:
        assert allowed in str(err.value)


def test_paper_linear_model_is_lightly_damped_oscillator_in_pitch():
    lm = delphin2_linear(variant="paper", thruster_lag=False)
    eig = np.linalg.eigvals(lm.A[2:, 2:])
    wn = abs(eig[0])
    assert 2 * math.pi / wn == pytest.approx(P.pitch_natural_period, rel=1e-6)
    assert -eig[0].real / wn == pytest.approx(P.pitch_damping_ratio, rel=1e-6)


# --------------------------------------------------------------------------------------------
# actuator map, surface, cos approximation
# --------------------------------------------------------------------------------------------


def test_thrust_to_rpm_values():
    T = 2.356
    expected = 1.13 * 60 * math.sqrt(T / (1000 * 0.46 * 0.07**4))
    assert thrust_to_rpm(T, P) == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(990.2, abs=0.1)
    assert isinstance(thrust_to_rpm(T), float)


def test_thrust_rpm_round_trip_and_clipping():
    T = np.array([-3.0, 0.0, 0.7, 2.36, 10.0, 12.0, 50.0])
    rpm = thrust_to_rpm(T, P)
    assert rpm.shape == T.shape
    assert rpm[0] == 0.0 and rpm[1] == 0.0
    assert rpm[-1] == 2300.0
    assert np.all(rpm <= 2300.0) and np.all(np.diff(rpm) >= 0)
    back = rpm_to_thrust(rpm, P)
    np.testing.assert_allclose(back, np.clip(T, 0.0, max_thrust(P)), rtol=1e-12)
    np.testing.assert_allclose(rpm_to_thrust([-100.0, 5000.0], P), [0.0, max_thrust(P)])
    rpm2 = np.linspace(0, 2300, 11)
    np.testing.assert_allclose(thrust_to_rpm(rpm_to_thrust(rpm2, P), P), rpm2, rtol=1e-12)


def test_max_thrust():
    expected = 1000 * 0.46 * 0.07**4 * (2300 / (1.13 * 60)) ** 2
    assert max_thrust(P) == pytest.approx(expected, rel=1e-12)
    assert max_thrust() == pytest.approx(12.71, abs=0.01)
    assert thrust_to_rpm(max_thrust(P), P) == pytest.approx(2300.0)
    assert max_thrust(P.with_changes(rpm_max=1150.0)) == pytest.approx(expected / 4)


def test_actuator_map_rejects_nan():
    with pytest.raises(ValidationError):
        thrust_to_rpm([1.0, math.nan])
    with pytest.raises(ValidationError):
        rpm_to_thrust(math.nan)


def test_surface_projection():
    x = np.array([-0.1, -0.5, 0.1, 0.2, 1.0, 2.0])
    y = surface_projection(x)
    np.testing.assert_array_equal(y, [0.0, 0.0, 0.1, 0.2, 1.0, 2.0])
    assert x[0] == -0.1  # input not modified
    np.testing.assert_array_equal(surface_projection([-0.1, 0.3, 0, 0]), [0.0, 0.3, 0, 0])
    below = np.array([0.5, -0.5, 0.0, 0.0])
    np.testing.assert_array_equal(surface_projection(below), below)
    stack = surface_projection([[-1.0, -1.0, 0, 0], [1.0, -1.0, 0, 0]])
    np.testing.assert_array_equal(stack, [[0.0, 0.0, 0, 0], [1.0, -1.0, 0, 0]])
    with pytest.raises(DimensionError):
        surface_projection([1.0])


def test_cos_approximation_error():
    err = cos_approximation_error(20.0)
    assert err == pytest.approx(1 - math.cos(math.radians(20.0)), rel=1e-12)
    assert err == pytest.approx(0.0603, abs=5e-5)
    assert err <= 0.061  # the paper's "at most ±6 %" (6.03 % measured)
    assert cos_approximation_error(10.0) < err
    assert cos_approximation_error(0.0) == 0.0
    with pytest.raises(ValidationError):
        cos_approximation_error(-5.0)
    with pytest.raises(ValidationError):
        cos_approximation_error("twenty")  # type: ignore[arg-type]
