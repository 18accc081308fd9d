"""Parameterisations of the move sequence ΔU = T θ: move blocking and Laguerre functions."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import positive_int


def check_blocks(blocks: Sequence[int], Nc: int) -> tuple[int, ...]:
    """Validate a move-blocking pattern: positive block lengths that add up to ``Nc``."""
    if isinstance(blocks, (str, bytes)) or not isinstance(blocks, Sequence) or not blocks:
        raise ValidationError(
            f"move_blocks must be a non-empty sequence of block lengths, got {blocks!r}"
        )
    out = tuple(positive_int(b, "move_blocks entry") for b in blocks)
    if sum(out) != Nc:
        raise ValidationError(
            f"move_blocks must add up to Nc={Nc} (the moves span the control horizon), "
            f"got {list(out)} (sum {sum(out)})"
        )
    return out


def blocking_matrix(blocks: Sequence[int], nu: int) -> np.ndarray:
    """Selection matrix T with ΔU (Nc·nu) = T θ, one move θ_b per block.

    The input is held constant inside a block: Δu is θ_b at the block's first sample and zero on
    the others, so blocks of one sample are the unblocked controller (T = I).
    """
    Nc = int(sum(blocks))
    T = np.zeros((Nc * nu, len(blocks) * nu))
    start = 0
    for b, length in enumerate(blocks):
        T[start * nu : (start + 1) * nu, b * nu : (b + 1) * nu] = np.eye(nu)
        start += length
    return T


def check_laguerre(laguerre: Sequence[float], Nc: int) -> tuple[float, int]:
    """Validate a Laguerre parameterisation ``(a, N)``: pole 0 ≤ a < 1, 1 ≤ N ≤ Nc functions."""
    if isinstance(laguerre, (str, bytes)) or not isinstance(laguerre, Sequence):
        raise ValidationError(f"laguerre must be a pair (a, N), got {laguerre!r}")
    if len(laguerre) != 2:
        raise ValidationError(f"laguerre must be a pair (a, N), got {laguerre!r}")
    try:
        a = float(laguerre[0])
    except (TypeError, ValueError):
        raise ValidationError(f"laguerre pole a must be a number, got {laguerre[0]!r}") from None
    if not 0.0 <= a < 1.0:
        raise ValidationError(f"laguerre pole a must satisfy 0 ≤ a < 1, got {a!r}")
    n = positive_int(laguerre[1], "laguerre N")
    if n > Nc:
        raise ValidationError(f"laguerre N must be ≤ Nc={Nc}, got {n}")
    return a, n


def laguerre_functions(a: float, N: int, length: int) -> np.ndarray:
    """Discrete Laguerre functions l_1 … l_N sampled at k = 0 … length−1 (Wang 2009, ch. 3).

    ``L(k+1) = A_l L(k)`` with ``L(0) = √β [1, −a, a², …]ᵀ``, ``β = 1 − a²`` and ``A_l`` lower
    triangular (``a`` on the diagonal, ``(−a)^{i−j−1} β`` below it). With ``a = 0`` the functions
    are unit pulses at k = 0 … N−1. Returns an array of shape ``(length, N)``.
    """
    beta = 1.0 - a * a
    A = np.zeros((N, N))
    for i in range(N):
        A[i, i] = a
        for j in range(i):
            A[i, j] = (-a) ** (i - j - 1) * beta
    L = np.sqrt(beta) * np.array([(-a) ** i for i in range(N)])
    out = np.empty((length, N))
    for k in range(length):
        out[k] = L
        L = A @ L
    return out


def laguerre_matrix(a: float, N: int, Nc: int, nu: int) -> np.ndarray:
    """T with ΔU (Nc·nu) = T η: ``Δu_j(k) = Σ_i l_i(k) η_ij`` (η ordered like ΔU: i-major).

    With ``a = 0`` and ``N = Nc`` this is the identity: η is ΔU itself.
    """
    lk = laguerre_functions(a, N, Nc)
    T = np.zeros((Nc * nu, N * nu))
    for j in range(nu):
        T[j::nu, j::nu] = lk
    return T
