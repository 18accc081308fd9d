"""Terminal weights of the augmented model: the Riccati cost-to-go or a user-given matrix."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel


def riccati_terminal_weight(
    augmented: LinearModel, output_weights: np.ndarray, du_weights: np.ndarray
) -> np.ndarray:
    """Terminal weight from the discrete algebraic Riccati equation of the augmented model.

    Solves ``P = AᵀPA − AᵀPB (R + BᵀPB)⁻¹ BᵀPA + CᵀQC`` for the augmented ``(A, B, C)`` with
    ``Q = diag(output_weights)`` and ``R = diag(du_weights)`` (the weights of the MPC cost)
    and returns ``P − CᵀQC``: the MPC cost already counts y(k+Np), so ``½ eᵀ(P − CᵀQC)e`` is the
    cost of the unconstrained LQR tail after the horizon. With ΔU free over the whole horizon
    (Nc = Np) the unconstrained MPC then equals the infinite-horizon LQR.

    Raises
    ------
    ValidationError
        When the equation has no stabilising solution (the augmented model is not stabilisable
        or the weighted output not detectable).

    """
    A, B, C = augmented.A, augmented.B, augmented.C
    Q = C.T @ np.diag(output_weights) @ C
    R = np.diag(du_weights)
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValidationError(
            f"terminal_weight='riccati': the Riccati equation of the augmented model has no "
            f"stabilising solution ({exc})"
        ) from None
    if not np.all(np.isfinite(P)):
        raise ValidationError("terminal_weight='riccati': the Riccati solution is not finite")
    tail = P - Q
    return 0.5 * (tail + tail.T)


def terminal_weight_matrix(
    spec: object, augmented: LinearModel, output_weights: np.ndarray, du_weights: np.ndarray
) -> np.ndarray | None:
    """The terminal weight of ``MPCSettings.terminal_weight`` for this augmented model (or None)."""
    if spec is None:
        return None
    if isinstance(spec, str):
        return riccati_terminal_weight(augmented, output_weights, du_weights)
    P = np.asarray(spec, dtype=float)
    n = augmented.nx
    if P.shape != (n, n):
        raise DimensionError(
            f"terminal_weight must be {n}×{n} (the augmented state [Δx; y]), got {P.shape}"
        )
    return P
