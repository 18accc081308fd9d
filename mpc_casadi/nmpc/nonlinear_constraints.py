"""Nonlinear path and terminal constraints ``lower ≤ h(x, u, p) ≤ upper``, hard or soft."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import to_float_array


def _bounds(value: Any, n: int, name: str) -> np.ndarray:
    arr = np.atleast_1d(to_float_array(value, name)).reshape(-1)
    if arr.shape[0] == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape[0] != n:
        raise DimensionError(f"{name} must be a scalar or have {n} entries, got {arr.shape[0]}")
    if np.any(np.isnan(arr)):
        raise ValidationError(f"{name} contains NaN")
    return arr


@dataclass(frozen=True)
class _Constraints:
    expr: Any
    upper: Any = 0.0
    lower: Any = -np.inf
    soft: bool = False
    penalty: Any = 1e3
    quadratic: float = 1.0

    def __post_init__(self) -> None:
        e = self.expr
        if not isinstance(e, (ca.SX, ca.MX)):
            raise ValidationError(f"expr must be a CasADi SX or MX expression, got "
                                  f"{type(e).__name__}")
        if e.shape[1] != 1 or e.shape[0] < 1:
            raise DimensionError(f"expr must be a non-empty column, got shape {e.shape}")
        n = e.shape[0]
        lo = _bounds(self.lower, n, "lower")
        hi = _bounds(self.upper, n, "upper")
        if np.any(lo > hi):
            raise ValidationError(f"lower must be ≤ upper, violated at rows "
                                  f"{np.flatnonzero(lo > hi).tolist()}")
        if np.any(lo == np.inf) or np.any(hi == -np.inf):
            raise ValidationError("a bound lower = +inf or upper = −inf has no feasible point")
        if not np.all(np.isfinite(lo) | np.isfinite(hi)):
            raise ValidationError("every constraint row needs a finite lower or upper bound")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if not isinstance(self.soft, (bool, np.bool_)):
            raise ValidationError(f"soft must be True or False, got {self.soft!r}")
        pen = _bounds(self.penalty, n, "penalty")
        if not np.all(np.isfinite(pen)) or np.any(pen <= 0):
            raise ValidationError(f"penalty must be finite and > 0, got {self.penalty!r}")
        object.__setattr__(self, "penalty", pen)
        q = float(self.quadratic)
        if not np.isfinite(q) or q <= 0:
            raise ValidationError(f"quadratic must be finite and > 0, got {self.quadratic!r}")
        object.__setattr__(self, "quadratic", q)

    @property
    def n(self) -> int:
        """Number of constraint rows."""
        return int(self.expr.shape[0])


class PathConstraints(_Constraints):
    """``lower ≤ h(x, u, p) ≤ upper`` on every interval (beside the input and state bounds).

    Rows are imposed at ``(x_i, u_i, p_i)`` for i = 0 … Np−1 — at i = 0 only the rows that
    depend on the inputs (``x_0`` is the measured state) — and the rows that depend on the states
    only also at the last node, so a state limit holds on the whole predicted trajectory.
    ``soft=True``: one slack per row and node with the exact L1 penalty ``penalty·σ`` plus
    ``½·quadratic·σ²`` (like :class:`~mpc_casadi.SoftOutputConstraints`): the constraint holds
    whenever it can, and the QP stays feasible when it cannot.

    Parameters
    ----------
    expr
        h: a CasADi column of the model's ``x``, ``u``, ``p``.
    upper, lower
        Bounds (scalars broadcast; ±inf: none; default ``h ≤ 0``).
    soft, penalty, quadratic
        Soft rows and their penalty weights (per row, > 0).

    """


class TerminalConstraints(_Constraints):
    """``lower ≤ h_N(x, p) ≤ upper`` at the last node, hard or soft (see PathConstraints)."""


def constraint_terms(value: Any, kind: type) -> tuple[Any, ...]:
    """None, one constraint object or a sequence of them as a tuple of ``kind``."""
    if value is None:
        return ()
    terms = (value,) if isinstance(value, _Constraints) else tuple(value)
    for t in terms:
        if type(t) is not kind:
            raise ValidationError(f"expected {kind.__name__} objects, got {type(t).__name__}")
    return terms


__all__ = ["PathConstraints", "TerminalConstraints", "constraint_terms"]
