"""Multi-rate outputs: a per-output measurement mask in the observer (partial measurements)."""

from __future__ import annotations

import numpy as np
import pytest

import mpc_casadi as mc
from mpc_casadi.codegen import generate
from mpc_casadi.core.augmented import augment
from mpc_casadi.core.errors import CodegenError

_A = np.array([[0, 1, 0, 0], [-2.0, -0.2, 1.0, 0], [0, 0, 0, 1], [1.0, 0, -1.5, -0.1]], dtype=float)
_B = np.array([[0, 0], [1.0, 0], [0, 0], [0, 0.5]])
_C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
PLANT = mc.LinearModel(_A, _B, _C).discretize(0.1)
LIMITS = mc.InputConstraints(u_min=[-1.0, -1.0], u_max=[1.0, 1.0], du_min=-0.3, du_max=0.3)
SETTINGS = mc.MPCSettings(Np=20, Nc=6, du_weight=0.5, output_weight=[1.0, 2.0])
R = np.array([0.2, 0.1])
PARTIAL = mc.FallbackSettings(partial_measurements=True)
SCHEDULE = [[True, True]] + [[False, True]] * 4  # depth 1 sample in 5, pitch every period


def _loop(ctrl, steps=200, sample=lambda k, y: y, w=(0.0, 0.0)):
    """Closed loop on the linear plant with an unmeasured constant input disturbance ``w``."""
    x = np.zeros(PLANT.nx)
    us, ys = [], []
    for k in range(steps):
        y = PLANT.C @ x
        u = ctrl.make_step(sample(k, y.copy()), R)
        x = PLANT.A @ x + PLANT.B @ (u + np.asarray(w))
        us.append(u)
        ys.append(y)
    return np.array(us), np.array(ys)


def _slow_depth(k, y):
    """Output 0 (depth) is sampled once in 5 periods; output 1 every period."""
    if k % 5:
        y[0] = np.nan
    return y


def test_mask_option_with_complete_measurements_is_todays_controller():
    gated = mc.FallbackSettings(max_innovation=0.5)
    old = mc.MPCController(PLANT, SETTINGS, LIMITS, fallback=gated)
    new = mc.MPCController(
        PLANT,
        SETTINGS,
        LIMITS,
        fallback=mc.FallbackSettings(max_innovation=0.5, partial_measurements=True),
    )
    spike = lambda k, y: y + (np.array([2.0, 0.0]) if k == 30 else 0.0)  # noqa: E731
    u_old, _ = _loop(old, 100, spike, w=(0.1, -0.05))
    u_new, _ = _loop(new, 100, spike, w=(0.1, -0.05))
    assert old.counters.invalid_measurement == new.counters.invalid_measurement == 1
    assert new.counters.partial_measurement == 0
    np.testing.assert_allclose(u_new, u_old, rtol=0, atol=1e-12)


@pytest.mark.parametrize("form", ["predictor", "filter"])
def test_slow_depth_sensor_converges_without_offset(form):
    aug = augment(PLANT)
    obs = mc.AugmentedObserver.dual_lqr(aug, form=form)
    assert obs.schedule_radius(SCHEDULE) < 0.9
    c = mc.MPCController(PLANT, SETTINGS, LIMITS, fallback=PARTIAL, observer=obs)
    _, y = _loop(c, 250, _slow_depth, w=(0.1, -0.05))
    assert c.counters.qp == 250 and c.counters.invalid_measurement == 0
    assert c.counters.partial_measurement == 200
    np.testing.assert_allclose(y[-20:], np.tile(R, (20, 1)), atol=1e-4)


def test_schedule_radius_flags_an_aggressive_design():
    """Large process noise trusts the pitch alone too much between depth samples."""
    aug = augment(PLANT)
    fast = mc.AugmentedObserver.kalman(aug, np.ones(aug.nx), [0.5, 0.5], form="filter")
    assert fast.schedule_radius([[True, True]]) < 1.0  # fine with every sample
    assert fast.schedule_radius(SCHEDULE) > 1.0  # diverges with depth 1 in 5
    with pytest.raises(mc.ValidationError, match="one row of 2"):
        fast.schedule_radius([[True]])


def test_slow_sensor_without_the_mask_loses_every_partial_sample():
    c = mc.MPCController(PLANT, SETTINGS, LIMITS)
    _loop(c, 50, _slow_depth)
    assert c.counters.invalid_measurement == 40 and c.counters.partial_measurement == 0


def test_gain_for_the_full_mask_is_the_design_gain():
    aug = augment(PLANT)
    for obs in (
        mc.AugmentedObserver.dual_lqr(aug),
        mc.AugmentedObserver.kalman(aug, np.ones(aug.nx), [0.5, 2.0], form="filter"),
    ):
        np.testing.assert_allclose(obs.gain_for(np.array([True, True])), obs.L, atol=1e-12)
        sub = obs.gain_for(np.array([False, True]))
        assert sub.shape == (aug.nx, 1)
        assert obs.gain_for(np.array([False, True])) is sub  # cached per mask
    user = mc.AugmentedObserver(aug, np.arange(12.0).reshape(6, 2))
    np.testing.assert_array_equal(user.gain_for(np.array([False, True])), user.L[:, [1]])


def test_partial_measurement_correction_uses_the_available_rows():
    aug = augment(PLANT)
    obs = mc.AugmentedObserver.dual_lqr(aug)
    obs.reset(np.full(aug.nx, 0.1))
    x0 = obs.x_hat.copy()
    y = np.array([np.nan, 0.3])
    mask = np.array([False, True])
    obs.make_step(y, mask)
    obs.predict(np.zeros(2))
    expected = aug.A @ x0 + obs.gain_for(mask) @ (y[1:] - aug.C[1:] @ x0)
    np.testing.assert_allclose(obs.x_hat, expected, atol=1e-15)


def test_gate_applies_to_each_available_output():
    c = mc.MPCController(
        PLANT, SETTINGS, LIMITS,
        fallback=mc.FallbackSettings(max_innovation=[0.5, 0.05], partial_measurements=True),
    )
    c.make_step([0.0, 0.0], R)
    c.make_step([np.nan, 0.04], R)  # inside the pitch gate: used
    assert c.counters.partial_measurement == 1 and c.counters.invalid_measurement == 0
    c.make_step([np.nan, 0.2], R)  # outside the pitch gate: skipped
    assert c.counters.invalid_measurement == 1
    c.make_step([np.nan, np.nan], R)  # nothing sampled: invalid, as before
    assert c.counters.invalid_measurement == 2
    c.make_step([np.inf, 0.0], R)  # an infinite value is corrupt, not "no sample"
    assert c.counters.invalid_measurement == 3


def test_partial_measurement_before_initialisation_waits():
    c = mc.MPCController(PLANT, SETTINGS, LIMITS, fallback=PARTIAL)
    c.make_step([np.nan, 0.0], R)
    assert not c.observer.initialized and c.counters.hold == 1
    c.make_step([0.0, 0.0], R)
    assert c.observer.initialized and c.counters.qp == 1


def test_partial_measurements_setting_is_validated():
    with pytest.raises(mc.ValidationError, match="partial_measurements"):
        mc.FallbackSettings(partial_measurements="yes")


def _stress(k, y):
    """Slow depth, a pitch spike on a partial sample, an all-NaN and an infinite sample."""
    y = _slow_depth(k, y)
    if k == 57:
        y[1] += 1.0
    elif k == 80:
        y[:] = np.nan
    elif k == 95:
        y[0] = np.inf
    return y


@pytest.mark.parametrize("form", ["predictor", "filter"])
@pytest.mark.parametrize("precision,tol", [("double", 1e-12), ("float", 1e-4)])
def test_partial_measurements_in_generated_c(tmp_path, form, precision, tol):
    from mpc_casadi.codegen import CompiledController, build_shared

    obs = mc.AugmentedObserver.dual_lqr(augment(PLANT), form=form)
    fb = mc.FallbackSettings(max_innovation=[0.5, 0.3], partial_measurements=True)
    c = mc.MPCController(PLANT, SETTINGS, LIMITS, fallback=fb, observer=obs)
    x = np.zeros(PLANT.nx)
    ys, us = [], []
    for k in range(200):
        y = _stress(k, PLANT.C @ x)
        u = c.make_step(y, R)
        ys.append(y)
        us.append(u)
        x = PLANT.A @ x + PLANT.B @ (u + np.array([0.1, -0.05]))
    assert c.counters.invalid_measurement == 3 and c.counters.partial_measurement == 159
    res = generate(c, tmp_path / f"{form}_{precision}", precision=precision)
    cc = CompiledController(res, build_shared(res))
    u_c = np.array([cc.make_step(y, R) for y in ys])
    err = np.abs(u_c - np.array(us)).max()
    assert err <= tol, err  # |u| ≤ 1: the float bound is relative to the input range


def test_generated_c_refuses_partial_measurements_for_many_outputs(tmp_path):
    big = mc.LinearModel(np.eye(7) * 0.9, np.ones((7, 1)), np.eye(7), 0.1)
    c = mc.MPCController(big, mc.MPCSettings(Np=5, Nc=2), fallback=PARTIAL)
    with pytest.raises(CodegenError, match="at most 6 outputs"):
        generate(c, tmp_path / "c")
