"""Variable scaling: typical magnitudes of states, inputs, parameters and outputs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import to_float_array


def _scale_vector(value: Any, n: int, name: str) -> np.ndarray:
    arr = np.atleast_1d(to_float_array(value, name)).reshape(-1)
    if arr.shape[0] == 1:
        arr = np.full(n, float(arr[0]))
    if arr.shape[0] != n:
        raise DimensionError(f"scaling {name} must be a scalar or have {n} entries, got "
                             f"{arr.shape[0]}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValidationError(f"scaling {name} must be finite and > 0, got {arr.tolist()}")
    return arr.copy()


@dataclass(frozen=True)
class Scaling:
    """Typical magnitudes: every solver works on ``x / x``, ``u / u`` (and ``p / p``).

    A solver sees the scaled variables ``x̃ = x ⊘ s_x``, ``ũ = u ⊘ s_u`` (and the dynamics
    defects divided by ``s_x``), so a model whose states lie between 1 and 1e4 gives the QP
    and NLP solvers numbers of order one; results are returned unscaled. ``"auto"`` in the
    controllers derives the magnitudes from the initial state and the finite bounds
    (:meth:`auto`).

    Parameters
    ----------
    x, u, p, y
        Positive scalars or one value per state / input / parameter / output (default 1).
        ``y`` scales output disturbances and soft output slacks, ``p`` estimated parameters.

    """

    x: Any = 1.0
    u: Any = 1.0
    p: Any = 1.0
    y: Any = 1.0

    def __post_init__(self) -> None:
        for name in ("x", "u", "p", "y"):
            arr = np.atleast_1d(to_float_array(getattr(self, name), name))
            if arr.ndim != 1 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValidationError(
                    f"scaling {name} must be finite and > 0, got {getattr(self, name)!r}"
                )

    def vectors(self, nx: int, nu: int, n_p: int, ny: int) -> tuple[np.ndarray, ...]:
        """``(s_x, s_u, s_p, s_y)`` as vectors of the model's sizes (typed errors otherwise)."""
        return (_scale_vector(self.x, nx, "x"), _scale_vector(self.u, nu, "u"),
                _scale_vector(self.p, n_p, "p") if n_p else np.ones(0),
                _scale_vector(self.y, ny, "y"))

    @classmethod
    def auto(cls, x0: Any, u_bounds: tuple[Any, Any] | None = None,
             x_bounds: tuple[Any, Any] | None = None, p: Any = None) -> Scaling:
        """Magnitudes from the initial state, the finite bounds and the parameter values.

        Each entry is the largest finite ``|value|`` among them (at least 1e-6 of the largest
        of the group, and 1 when all are zero).
        """
        def mag(*arrays: Any) -> np.ndarray:
            cols = [np.abs(np.atleast_1d(np.asarray(a, dtype=float))) for a in arrays
                    if a is not None]
            m = np.max(np.vstack([np.where(np.isfinite(c), c, 0.0) for c in cols]), axis=0)
            top = float(m.max(initial=0.0))
            if top == 0.0:
                return np.ones_like(m)
            return np.where(m > 1e-6 * top, m, np.where(m > 0, 1e-6 * top, 1.0))

        x = mag(x0, *(x_bounds or ()))
        u = mag(*(u_bounds or ())) if u_bounds is not None else np.ones(1)
        pv = mag(p) if p is not None and np.size(p) else np.ones(1)
        return cls(x=x, u=u, p=pv)


__all__ = ["Scaling"]
