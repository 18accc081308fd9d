"""The SQP Hessian: Gauss–Newton or exact, convexified block by block so every QP is convex."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import one_of

HESSIAN_KINDS = ("gauss_newton", "exact")
CONVEXIFICATIONS = ("clip", "shift", "none")


@dataclass(frozen=True)
class HessianSettings:
    """The Hessian of the SQP/RTI subproblems.

    ``kind="gauss_newton"``: ``JᵀWJ`` of every least-squares term (tracking, NLS, Δu, slack
    quadratics) plus the exact Hessian of the general stage/terminal costs; ``"exact"``: the
    Hessian of the Lagrangian (costs and constraint curvature, with the last QP's multipliers).

    The non-Gauss–Newton part is made convex before it enters a QP. Its sparsity graph splits
    into independent blocks (one per shooting node and move, for a multiple-shooting OCP); each
    block ``V Λ Vᵀ`` is replaced by

    - ``convexify="clip"`` (default): ``V max(Λ, δ) Vᵀ`` — eigenvalue clipping, the nearest
      PSD matrix in the Frobenius norm when ``δ = 0``;
    - ``"shift"``: ``H_b + max(0, δ − λ_min) I`` — a Levenberg–Marquardt shift of the block;
    - ``"none"``: kept as is; a nonconvex QP is then refused by the QP layer's convexity check
      (status ``nonconvex``) and the controller falls back.

    with ``δ = min_eigenvalue``. At a converged SQP point the step is zero whatever the
    (positive definite on the null space) Hessian, so a convexified SQP converges to the same
    KKT point as IPOPT.

    """

    kind: str = "gauss_newton"
    convexify: str = "clip"
    min_eigenvalue: float = 0.0

    def __post_init__(self) -> None:
        one_of(self.kind, "hessian kind", HESSIAN_KINDS)
        one_of(self.convexify, "convexify", CONVEXIFICATIONS)
        d = float(self.min_eigenvalue)
        if not np.isfinite(d) or d < 0:
            raise ValidationError(f"min_eigenvalue must be finite and ≥ 0, got "
                                  f"{self.min_eigenvalue!r}")
        object.__setattr__(self, "min_eigenvalue", d)


def hessian_blocks(H: np.ndarray) -> list[np.ndarray]:
    """Index sets of the connected blocks of ``H``'s sparsity graph (nonzero rows only)."""
    nz = np.flatnonzero(np.any(H != 0.0, axis=1))
    if nz.size == 0:
        return []
    sub = scipy.sparse.csr_matrix(H[np.ix_(nz, nz)] != 0.0)
    n_comp, labels = scipy.sparse.csgraph.connected_components(sub, directed=False)
    order = np.argsort(labels, kind="stable")
    splits = np.cumsum(np.bincount(labels, minlength=n_comp))[:-1]
    return [nz[idx] for idx in np.split(order, splits)]


def convexify(H: np.ndarray, settings: HessianSettings) -> tuple[np.ndarray, int]:
    """``H`` made PSD block by block (see :class:`HessianSettings`).

    Returns the convexified matrix and the number of blocks that were changed.
    """
    H = 0.5 * (H + H.T)
    if settings.convexify == "none":
        return H, 0
    delta = settings.min_eigenvalue
    out = H.copy()
    changed = 0
    for idx in hessian_blocks(H):
        blk = H[np.ix_(idx, idx)]
        lam, V = np.linalg.eigh(blk)
        if lam.min() >= delta:
            continue
        changed += 1
        if settings.convexify == "clip":
            new = (V * np.maximum(lam, delta)) @ V.T
        else:
            new = blk + (delta - lam.min()) * np.eye(idx.size)
        out[np.ix_(idx, idx)] = 0.5 * (new + new.T)
    return out, changed


__all__ = ["HessianSettings", "convexify", "hessian_blocks"]
