"""Controller tuning settings as a frozen, self-validating dataclass."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ValidationError
from .validation import one_of, positive_int, to_float_array

FORMULATIONS = ("condensed", "sparse")


@dataclass(frozen=True)
class MPCSettings:
    """Horizons, weights and formulation of a linear MPC controller.

    Parameters
    ----------
    Np, Nc
        Prediction and control horizons in samples, ``Np ≥ Nc ≥ 1``.
    input_weight
        R̄ = blockdiag(diag(r), …): a scalar (the paper's R̄ = r·I) or one weight per input, > 0.
    output_weight
        Q̄ = blockdiag(diag(q), …) on the tracking error: a scalar (the paper's Q = I) or one
        weight per output, ≥ 0 and not all zero.
    constrained_moves
        How many of the Nc moves carry the input constraints (None: all of them; the onboard
        Delphin2 controller used 1).
    formulation
        ``"condensed"`` (Wang: ΔU only) or ``"sparse"`` (predicted states as variables too).

    """

    Np: int
    Nc: int
    input_weight: Any = 1.0
    output_weight: Any = 1.0
    constrained_moves: int | None = None
    formulation: str = "condensed"
    _r: np.ndarray = field(init=False, repr=False, compare=False)
    _q: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        positive_int(self.Np, "Np")
        positive_int(self.Nc, "Nc")
        if self.Nc > self.Np:
            raise ValidationError(f"Nc must be ≤ Np, got Nc={self.Nc} > Np={self.Np}")
        if self.constrained_moves is not None:
            positive_int(self.constrained_moves, "constrained_moves")
            if self.constrained_moves > self.Nc:
                raise ValidationError(
                    f"constrained_moves must be ≤ Nc={self.Nc}, got {self.constrained_moves}"
                )
        one_of(self.formulation, "formulation", FORMULATIONS)
        r = np.atleast_1d(to_float_array(self.input_weight, "input_weight"))
        q = np.atleast_1d(to_float_array(self.output_weight, "output_weight"))
        if r.ndim != 1 or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValidationError(
                f"input_weight must be positive (R̄ positive definite), got {self.input_weight!r}"
            )
        if q.ndim != 1 or not np.all(np.isfinite(q)) or np.any(q < 0) or not np.any(q > 0):
            raise ValidationError(
                f"output_weight must be ≥ 0 and not all zero (Q̄ positive semidefinite), "
                f"got {self.output_weight!r}"
            )
        object.__setattr__(self, "_r", r)
        object.__setattr__(self, "_q", q)

    @property
    def n_constrained(self) -> int:
        """Number of moves that carry the input constraints."""
        return self.Nc if self.constrained_moves is None else self.constrained_moves

    def input_weights(self, nu: int) -> np.ndarray:
        """Per-input weight vector of length ``nu``."""
        return _broadcast(self._r, nu, "input_weight", "inputs")

    def output_weights(self, ny: int) -> np.ndarray:
        """Per-output weight vector of length ``ny``."""
        return _broadcast(self._q, ny, "output_weight", "outputs")


def _broadcast(w: np.ndarray, n: int, name: str, what: str) -> np.ndarray:
    if w.shape[0] == 1:
        return np.full(n, w[0])
    if w.shape[0] != n:
        raise ValidationError(f"{name} has {w.shape[0]} entries but the model has {n} {what}")
    return w
