"""Prediction matrices F and Φ over the horizon (the seed paper's eqs. 9–10)."""

from __future__ import annotations

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.validation import positive_int


def prediction_matrices(model: LinearModel, Np: int, Nc: int) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(F, Phi)`` such that ``Y = F x(k) + Phi ΔU`` stacks y(k+1) … y(k+Np).

    Parameters
    ----------
    model
        Discrete (augmented) model ``(A, B, C)``.
    Np, Nc
        Prediction and control horizons, ``Np ≥ Nc ≥ 1``.

    Returns
    -------
    F : ndarray, shape (Np·ny, nx)
        Rows ``C A^i`` for i = 1 … Np.
    Phi : ndarray, shape (Np·ny, Nc·nu)
        Block lower-triangular Toeplitz matrix of Markov parameters ``C A^(i-j) B``.

    """
    Np = positive_int(Np, "Np")
    Nc = positive_int(Nc, "Nc")
    if Nc > Np:
        raise ValidationError(f"Nc must be ≤ Np, got Nc={Nc} > Np={Np}")
    A, B, C = model.A, model.B, model.C
    ny, nu, nx = model.ny, model.nu, model.nx
    F = np.empty((Np * ny, nx))
    markov = np.empty((Np, ny, nu))  # markov[i] = C A^i B
    CAi = C.copy()
    for i in range(Np):
        markov[i] = CAi @ B
        CAi = CAi @ A
        F[i * ny : (i + 1) * ny] = CAi
    Phi = np.zeros((Np * ny, Nc * nu))
    for j in range(Nc):
        for i in range(j, Np):
            Phi[i * ny : (i + 1) * ny, j * nu : (j + 1) * nu] = markov[i - j]
    return F, Phi
