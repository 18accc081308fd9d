"""Wang's augmented model with an embedded integrator (the seed paper's eq. 8)."""

from __future__ import annotations

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.linear_model import LinearModel


def augment(model: LinearModel) -> LinearModel:
    r"""Embed an integrator: state ``[Δx_m(k); y(k)]``, input ``Δu(k)``, output ``y(k)``.

    .. math::
        A = \begin{bmatrix} A_d & 0 \\ C_d A_d & I \end{bmatrix},\;
        B = \begin{bmatrix} B_d \\ C_d B_d \end{bmatrix},\; C = [0 \; I]

    Parameters
    ----------
    model
        Discrete plant model ``(A_d, B_d, C_d)``.

    Returns
    -------
    LinearModel
        The augmented model, with the same sample time.

    Raises
    ------
    ValidationError
        If ``model`` is continuous.

    """
    if not model.is_discrete:
        raise ValidationError(
            "augment needs a discrete model; call LinearModel.discretize(dt) first"
        )
    nx, ny = model.nx, model.ny
    Ad, Bd, Cd = model.A, model.B, model.C
    A = np.block([[Ad, np.zeros((nx, ny))], [Cd @ Ad, np.eye(ny)]])
    B = np.vstack([Bd, Cd @ Bd])
    C = np.hstack([np.zeros((ny, nx)), np.eye(ny)])
    names = tuple(f"d{n}" for n in model.state_names) + model.output_names
    return LinearModel(
        A, B, C, model.dt, names, tuple(f"d{n}" for n in model.input_names), model.output_names
    )
