"""Model parameter values: one constant vector, or a preview over the nodes of a horizon."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import to_float_array


def parameter_vector(value: Any, n_p: int, name: str = "p") -> np.ndarray:
    """``value`` as a finite parameter vector of length ``n_p`` (a scalar broadcasts).

    Raises
    ------
    DimensionError
        If the length is wrong.
    ValidationError
        If an entry is NaN or infinite.

    """
    arr = to_float_array(value, name)
    if arr.ndim == 0:
        arr = np.full(n_p, float(arr))
    arr = arr.reshape(-1) if arr.ndim == 2 and 1 in arr.shape else arr
    if arr.ndim != 1 or arr.shape[0] != n_p:
        raise DimensionError(
            f"{name} must be a vector of {n_p} parameter values, got an array of shape "
            f"{np.shape(value)}"
        )
    _finite(arr, name)
    return arr.copy()


def parameter_preview(value: Any, n_p: int, n_nodes: int, name: str = "p") -> np.ndarray:
    """Parameter values at ``n_nodes`` nodes as an ``(n_nodes, n_p)`` array.

    ``value`` is one vector (the same value at every node) or a preview with one row per node;
    a preview with ``n_nodes − 1`` rows is extended by repeating its last row (a preview given
    per interval, the last node then keeps the last interval's value).

    Raises
    ------
    DimensionError
        If the shape is neither ``(n_p,)``, ``(n_nodes, n_p)`` nor ``(n_nodes − 1, n_p)``.
    ValidationError
        If an entry is NaN or infinite.

    """
    arr = to_float_array(value, name)
    if arr.ndim <= 1:
        return np.tile(parameter_vector(arr, n_p, name), (n_nodes, 1))
    if arr.ndim != 2 or arr.shape[1] != n_p or arr.shape[0] not in (n_nodes, n_nodes - 1):
        raise DimensionError(
            f"{name} must be {n_p} parameter values or a preview of shape ({n_nodes}, {n_p}) "
            f"(or ({n_nodes - 1}, {n_p}), one row per interval), got shape {arr.shape}"
        )
    _finite(arr, name)
    if arr.shape[0] == n_nodes - 1:
        arr = np.vstack([arr, arr[-1:]]) if n_nodes > 1 else arr
    return np.ascontiguousarray(arr, dtype=float)


def _finite(arr: np.ndarray, name: str) -> None:
    bad = ~np.isfinite(arr)
    if np.any(bad):
        raise ValidationError(
            f"{name} contains NaN or infinite parameter values at "
            f"{np.argwhere(bad).tolist()}"
        )


__all__ = ["parameter_preview", "parameter_vector"]
