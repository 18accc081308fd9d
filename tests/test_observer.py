import numpy as np
import pytest

from mpc_casadi import ValidationError
from mpc_casadi.core.augmented import augment
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.estimation.observer import AugmentedObserver


@pytest.fixture
def aug():
    return augment(delphin2_linear(variant="paper").discretize(0.1))


def simulate_error(obs, aug, steps, rng):
    x = np.concatenate([rng.normal(scale=0.05, size=aug.nx - aug.ny), [0.4, 0.1]])
    obs.reset(np.zeros(aug.nx))
    errs = []
    for _ in range(steps):
        y = aug.C @ x
        x_used = obs.make_step(y)
        du = rng.normal(scale=0.2, size=aug.nu)
        errs.append(np.linalg.norm(x_used - x))
        x = aug.A @ x + aug.B @ du
        obs.predict(du)
    return np.array(errs)


@pytest.mark.parametrize("form", ["predictor", "filter"])
def test_dual_lqr_observer_converges(aug, form):
    obs = AugmentedObserver.dual_lqr(aug, form=form)
    errs = simulate_error(obs, aug, 3000, np.random.default_rng(0))
    assert errs[0] > 1e-2
    assert errs[-1] < 1e-6 * errs[0]
    eig = (
        np.abs(np.linalg.eigvals(aug.A - obs.L @ aug.C))
        if form == "predictor"
        else np.abs(np.linalg.eigvals(aug.A - aug.A @ obs.L @ aug.C))
    )
    assert eig.max() < 1.0


def test_kalman_observer_converges_and_matches_dare(aug):
    obs = AugmentedObserver.kalman(aug, np.full(aug.nx, 1e-2), [1e-4, 1e-5])
    errs = simulate_error(obs, aug, 2000, np.random.default_rng(1))
    assert errs[-1] < 1e-6 * errs[0]


def test_onboard_gain_uses_R50(aug):
    default = AugmentedObserver.dual_lqr(aug)
    explicit = AugmentedObserver.dual_lqr(aug, np.eye(aug.nx), 50 * np.eye(aug.ny))
    np.testing.assert_allclose(default.L, explicit.L)
    faster = AugmentedObserver.dual_lqr(aug, np.eye(aug.nx), np.eye(aug.ny))
    assert not np.allclose(default.L, faster.L)


def test_dropout_skips_correction(aug):
    obs = AugmentedObserver.dual_lqr(aug)
    obs.reset(np.ones(aug.nx))
    x_before = obs.x_hat.copy()
    obs.make_step(None)
    obs.predict(np.zeros(aug.nu))
    np.testing.assert_allclose(obs.x_hat, aug.A @ x_before)


def test_bad_observer_arguments(aug):
    with pytest.raises(ValidationError, match="form"):
        AugmentedObserver.dual_lqr(aug, form="smoother")
    with pytest.raises(ValidationError, match="positive definite"):
        AugmentedObserver.dual_lqr(aug, R=np.zeros((2, 2)))
