import numpy as np
import pytest

from mpc_casadi import LinearModel, ValidationError
from mpc_casadi.core.augmented import augment
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.linear.formulation import CondensedFormulation
from mpc_casadi.linear.prediction import prediction_matrices
from mpc_casadi.linear.settings import MPCSettings


def random_plant(rng, nx=3, nu=2, ny=2, dt=0.1):
    A = rng.normal(size=(nx, nx))
    A = 0.95 * A / max(1.0, np.max(np.abs(np.linalg.eigvals(A))))
    return LinearModel(A, rng.normal(size=(nx, nu)), rng.normal(size=(ny, nx)), dt)


def test_augmented_model_tracks_plant_differences():
    rng = np.random.default_rng(1)
    plant = random_plant(rng)
    aug = augment(plant)
    u_prev = rng.normal(size=plant.nu)
    x_prev = rng.normal(size=plant.nx)
    x = plant.A @ x_prev + plant.B @ u_prev
    z = np.concatenate([x - x_prev, plant.C @ x])
    for _ in range(5):
        u = u_prev + rng.normal(size=plant.nu)
        x_next = plant.A @ x + plant.B @ u
        z = aug.A @ z + aug.B @ (u - u_prev)
        np.testing.assert_allclose(z[: plant.nx], x_next - x, atol=1e-12)
        np.testing.assert_allclose(aug.C @ z, plant.C @ x_next, atol=1e-12)
        x, u_prev = x_next, u


@pytest.mark.parametrize(("Np", "Nc"), [(1, 1), (7, 3), (12, 12), (20, 1)])
def test_F_and_Phi_equal_direct_rollout(Np, Nc):
    rng = np.random.default_rng(Np * 10 + Nc)
    aug = augment(random_plant(rng, nx=3, nu=2, ny=2))
    F, Phi = prediction_matrices(aug, Np, Nc)
    assert F.shape == (Np * aug.ny, aug.nx)
    assert Phi.shape == (Np * aug.ny, Nc * aug.nu)
    x0 = rng.normal(size=aug.nx)
    dU = rng.normal(size=Nc * aug.nu)
    x, ys = x0.copy(), []
    for i in range(Np):
        du = dU[i * aug.nu : (i + 1) * aug.nu] if i < Nc else np.zeros(aug.nu)
        x = aug.A @ x + aug.B @ du
        ys.append(aug.C @ x)
    np.testing.assert_allclose(F @ x0 + Phi @ dU, np.concatenate(ys), rtol=1e-10, atol=1e-10)


def test_reference_term_is_last_ny_columns_and_E_matches_explicit_weights():
    rng = np.random.default_rng(3)
    plant = random_plant(rng, nx=4, nu=2, ny=3)
    s = MPCSettings(Np=9, Nc=4, du_weight=[0.5, 2.0], output_weight=[1.0, 3.0, 0.5])
    f = CondensedFormulation.build(plant, s, InputConstraints.unconstrained(2))
    Rs_bar = np.kron(np.ones((s.Np, 1)), np.eye(plant.ny))
    Qbar = np.kron(np.eye(s.Np), np.diag([1.0, 3.0, 0.5]))
    Rbar = np.kron(np.eye(s.Nc), np.diag([0.5, 2.0]))
    np.testing.assert_allclose(f.Rq, f.Phi.T @ Qbar @ Rs_bar, atol=1e-10)
    np.testing.assert_allclose(f.Rq, (f.Phi.T @ Qbar @ f.F)[:, -plant.ny :], atol=1e-10)
    np.testing.assert_allclose(f.E, f.Phi.T @ Qbar @ f.Phi + Rbar, atol=1e-10)


def test_paper_eq11_closed_form_identity_Q_equals_I():
    rng = np.random.default_rng(4)
    plant = random_plant(rng)
    s = MPCSettings(Np=15, Nc=5, du_weight=1.25)
    f = CondensedFormulation.build(plant, s, InputConstraints.unconstrained(2))
    x = rng.normal(size=f.augmented.nx)
    r = rng.normal(size=plant.ny)
    Rs = np.kron(np.ones(s.Np), r)
    E = f.Phi.T @ f.Phi + 1.25 * np.eye(s.Nc * plant.nu)
    dU_eq11 = np.linalg.inv(E) @ (f.Phi.T @ Rs - f.Phi.T @ f.F @ x)
    np.testing.assert_allclose(f.unconstrained(x, r), dU_eq11, rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize(("Np", "Nc"), [(3, 4), (0, 1), (5, 0)])
def test_bad_horizons_raise(Np, Nc):
    aug = augment(random_plant(np.random.default_rng(0)))
    with pytest.raises(ValidationError):
        prediction_matrices(aug, Np, Nc)


def test_augment_requires_discrete_model():
    plant = LinearModel(np.eye(2), np.ones((2, 1)), np.ones((1, 2)))
    with pytest.raises(ValidationError, match="discrete"):
        augment(plant)
