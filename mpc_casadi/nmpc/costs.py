"""Cost terms of the nonlinear OCP: nonlinear least squares, general stage and terminal costs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import check_psd, to_float_array


def _expr(value: Any, name: str, scalar: bool = False) -> Any:
    if not isinstance(value, (ca.SX, ca.MX)):
        raise ValidationError(f"{name} must be a CasADi SX or MX expression, got "
                              f"{type(value).__name__}")
    if value.shape[1] != 1 or (scalar and value.shape[0] != 1):
        want = "a scalar" if scalar else "a column vector"
        raise DimensionError(f"{name} must be {want}, got shape {value.shape}")
    return value


def _weight(value: Any, n: int, name: str) -> np.ndarray:
    if value is None:
        return np.eye(n)
    arr = to_float_array(value, name)
    if arr.ndim <= 1:
        arr = np.atleast_1d(arr)
        if arr.shape[0] == 1:
            arr = np.full(n, float(arr[0]))
        if arr.shape[0] != n:
            raise DimensionError(f"{name} must have {n} diagonal entries, got {arr.shape[0]}")
        arr = np.diag(arr)
    if arr.shape != (n, n):
        raise DimensionError(f"{name} must be {n}×{n}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{name} contains NaN or infinite entries")
    arr = 0.5 * (arr + arr.T)
    check_psd(arr, name)
    return arr


@dataclass(frozen=True)
class NonlinearLeastSquares:
    """½‖ρ(x, u, p) − ρ_ref‖²_W on every interval and ½‖ρ_N(x, p) − ρ_ref‖²_{W_N} at the end.

    The stage residual is evaluated at ``(x_i, u_i, p_i)``, i = 0 … Np−1, the terminal one at
    ``(x_Np, p_Np)``; expressions use the model's symbols ``x``, ``u``, ``p``. The SQP and RTI
    solvers use the Gauss–Newton Hessian ``JᵀWJ`` (always convex), IPOPT the exact one. With
    ``ρ = y(x) − r`` (``reference="setpoint"``), diagonal ``W = Q`` and ``W_N = Q +
    terminal_weight`` this is the tracking cost of :class:`~mpc_casadi.nmpc.NMPCSettings` (up to
    the constant stage-0 term).

    Parameters
    ----------
    residual
        Stage residual ρ (column; None: no stage term).
    weight
        W: a full PSD matrix, a vector (its diagonal), a scalar or None (identity).
    terminal_residual, terminal_weight
        Terminal residual ρ_N of ``(x, p)`` and its weight.
    reference
        None (no reference), ``"setpoint"`` (subtract the controller's set-point ``r``: the
        residuals then have one row per output) or a constant vector.
    terminal_reference
        The same for the terminal residual (None: ``reference``).

    """

    residual: Any = None
    weight: Any = None
    terminal_residual: Any = None
    terminal_weight: Any = None
    reference: Any = None
    terminal_reference: Any = None

    def __post_init__(self) -> None:
        if self.terminal_reference is None:
            object.__setattr__(self, "terminal_reference", self.reference)
        if self.residual is None and self.terminal_residual is None:
            raise ValidationError("NonlinearLeastSquares needs a residual or a terminal_residual")
        for res, w, name in ((self.residual, "weight", "residual"),
                             (self.terminal_residual, "terminal_weight", "terminal_residual")):
            if res is not None:
                _expr(res, name)
                object.__setattr__(self, w, _weight(getattr(self, w), res.shape[0], w))
        for name in ("reference", "terminal_reference"):
            ref = getattr(self, name)
            if isinstance(ref, str):
                if ref != "setpoint":
                    raise ValidationError(f"{name} must be None, 'setpoint' or a vector, got "
                                          f"{ref!r}")
            elif ref is not None:
                arr = np.atleast_1d(to_float_array(ref, name))
                if not np.all(np.isfinite(arr)):
                    raise ValidationError(f"{name} contains NaN or infinite entries")
                object.__setattr__(self, name, arr)


@dataclass(frozen=True)
class StageCost:
    """A Lagrange term ℓ(x, u, p) summed over the intervals i = 0 … Np−1 (any CasADi scalar).

    E.g. an economic cost ``-x[2]``. Its Hessian is exact in every solver; the SQP/RTI QPs
    convexify it (:class:`~mpc_casadi.nmpc.HessianSettings`).
    """

    expr: Any

    def __post_init__(self) -> None:
        _expr(self.expr, "StageCost.expr", scalar=True)


@dataclass(frozen=True)
class TerminalCost:
    """A Mayer term m(x, p) at the last node (any CasADi scalar of the states and parameters)."""

    expr: Any

    def __post_init__(self) -> None:
        _expr(self.expr, "TerminalCost.expr", scalar=True)


COST_TYPES = (NonlinearLeastSquares, StageCost, TerminalCost)


def cost_terms(cost: Any) -> tuple[Any, ...]:
    """``cost`` (one term, a sequence of terms or None) as a tuple of validated terms."""
    if cost is None:
        return ()
    terms = (cost,) if isinstance(cost, COST_TYPES) else tuple(cost)
    for t in terms:
        if not isinstance(t, COST_TYPES):
            raise ValidationError(
                "cost must be NonlinearLeastSquares, StageCost, TerminalCost or a sequence of "
                f"them, got {type(t).__name__}"
            )
    return terms


__all__ = ["NonlinearLeastSquares", "StageCost", "TerminalCost", "cost_terms"]
