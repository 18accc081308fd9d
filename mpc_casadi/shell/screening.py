"""Signal screening: shape, NaN/inf and plausibility-range checks of measurements and set-points."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import to_float_array

_all = np.logical_and.reduce  # (vector).all() without the method's Python wrapper


class SignalScreen:
    """Checks one signal of fixed length against its plausibility range ``[lo, hi]``.

    :meth:`check` returns ``(array, True)`` for a finite vector inside the range, ``(None,
    False)`` for one with NaN/inf or an entry outside it (or raises :class:`ValidationError`
    with ``raise_invalid``), and always raises :class:`DimensionError` for a wrong shape. The
    test is one vectorised comparison (NaN compares False), with a fast path for a float64
    vector of the right shape.
    """

    __slots__ = ("hi", "lo", "name", "raise_invalid", "size")

    def __init__(
        self, name: str, size: int, lo: np.ndarray, hi: np.ndarray, raise_invalid: bool
    ) -> None:
        self.name = name
        self.size = int(size)
        self.lo = np.asarray(lo, dtype=float)
        self.hi = np.asarray(hi, dtype=float)
        self.raise_invalid = bool(raise_invalid)

    def inside(self, arr: np.ndarray) -> bool:
        """True when every entry is inside the range (False for NaN), rows of a preview too."""
        return bool(((arr >= self.lo) & (arr <= self.hi)).all())

    def as_vector(self, value: Any) -> np.ndarray:
        """``value`` as a float vector of length :attr:`size` (raises a typed error)."""
        arr = None if value is None else to_float_array(value, self.name).reshape(-1)
        if arr is None or arr.shape[0] != self.size:
            got = None if arr is None else arr.shape
            raise DimensionError(f"{self.name} must be a vector of length {self.size}, got {got}")
        return arr

    def check(self, value: Any) -> tuple[np.ndarray | None, bool]:
        """Shape check (raises), then NaN/inf or outside the range → ``(None, False)``."""
        if (
            type(value) is np.ndarray
            and value.dtype == np.float64
            and value.shape == (self.size,)
            and _all((value >= self.lo) & (value <= self.hi))  # the per-step fast path
        ):
            return value, True
        arr = self.as_vector(value)
        if self.inside(arr):
            return arr, True
        return self.reject(arr)

    def reject(self, arr: np.ndarray) -> tuple[None, bool]:
        """The answer for an invalid signal: ``(None, False)``, or raise with ``raise_invalid``."""
        if self.raise_invalid:
            if not np.all(np.isfinite(arr)):
                raise ValidationError(
                    f"{self.name} contains NaN or infinite entries: {arr.tolist()}"
                )
            raise ValidationError(
                f"{self.name} has implausible entries (outside {self.lo.tolist()} … "
                f"{self.hi.tolist()}): {arr.tolist()}"
            )
        return None, False


__all__ = ["SignalScreen"]
