"""Unconstrained closed-loop poles of an MPC controller, its observer and a linear plant."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.linear.controller import MPCController


def unconstrained_gain(controller: MPCController) -> np.ndarray:
    """State feedback of the first move without constraints: ``Δu = −K x̂ + K_r r``.

    Returns ``K`` (nu × n_aug), the first ``nu`` rows of ``E⁻¹ F_q`` (eq. 11 of the paper).
    """
    f = controller.formulation
    f = getattr(f, "condensed", f)
    n = f.n_du
    K = scipy.linalg.solve(f.hard_E, f.Fq[:n], assume_a="pos")
    return K[: controller.nu]


def closed_loop_matrix(controller: MPCController, plant: LinearModel | None = None) -> np.ndarray:
    """State matrix of plant, observer and unconstrained MPC in closed loop (r = 0).

    State ``[x_p; u_prev; x̂]``: at step k the controller applies ``u = u_prev − K x̂`` to the
    plant ``x_p⁺ = A_p x_p + B_p u`` (``y = C_p x_p``), and the predictor observer updates
    ``x̂⁺ = A x̂ + B Δu + L (y − C x̂)``. ``plant`` defaults to the controller's own model; a
    different plant (another order, other parameters) must have the same inputs and outputs.
    """
    p = controller.plant if plant is None else plant
    if not p.is_discrete:
        raise ValidationError("the plant must be discrete: call plant.discretize(dt) first")
    if p.nu != controller.nu or p.ny != controller.ny:
        raise DimensionError(
            f"plant has {p.nu} inputs / {p.ny} outputs, the controller {controller.nu} / "
            f"{controller.ny}"
        )
    obs = controller.observer
    if obs.form != "predictor":
        raise ValidationError("closed_loop_matrix models the predictor observer form")
    A, B, C, L = obs.model.A, obs.model.B, obs.model.C, obs.L
    K = unconstrained_gain(controller)
    nx, nu, na = p.nx, p.nu, A.shape[0]
    top = np.hstack([p.A, p.B, -p.B @ K])
    mid = np.hstack([np.zeros((nu, nx)), np.eye(nu), -K])
    bot = np.hstack([L @ p.C, np.zeros((na, nu)), A - B @ K - L @ C])
    return np.vstack([top, mid, bot])


def spectral_radius(controller: MPCController, plant: LinearModel | None = None) -> float:
    """Largest closed-loop pole modulus: < 1 means the unconstrained loop is stable.

    The input integrator gives one pole per input at 1 exactly when ``K`` leaves ``u`` free;
    offset-free MPC moves it inside, so a value ≥ 1 (to 1e-9) flags an unstable candidate.
    """
    return float(np.max(np.abs(np.linalg.eigvals(closed_loop_matrix(controller, plant)))))
