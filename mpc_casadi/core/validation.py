"""Small validators that turn bad input into typed errors naming the bad value."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError


def as_matrix(
    value: Any, name: str, shape: tuple[int | None, int | None] | None = None
) -> np.ndarray:
    """Return ``value`` as a finite 2-D float array, checking its shape.

    Parameters
    ----------
    value
        Array-like input.
    name
        Name used in error messages.
    shape
        Expected ``(rows, cols)``; ``None`` entries are not checked.

    Raises
    ------
    DimensionError
        If the array is not 2-D or has the wrong shape.
    ValidationError
        If it contains NaN or infinite entries.

    """
    arr = to_float_array(value, name)
    if arr.ndim != 2:
        raise DimensionError(f"{name} must be a 2-D matrix, got an array of shape {arr.shape}")
    if shape is not None:
        for axis, expected in enumerate(shape):
            if expected is not None and arr.shape[axis] != expected:
                raise DimensionError(f"{name} must have shape {_fmt_shape(shape)}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValidationError(f"{name} contains NaN or infinite entries")
    return arr


def as_vector(
    value: Any, name: str, size: int | None = None, *, allow_inf: bool = False
) -> np.ndarray:
    """Return ``value`` as a 1-D float array of length ``size`` (scalars are broadcast).

    Raises
    ------
    DimensionError
        If the length is wrong.
    ValidationError
        If it contains NaN (or infinite entries when ``allow_inf`` is False).

    """
    arr = to_float_array(value, name)
    if arr.ndim == 0 and size is not None:
        arr = np.full(size, float(arr))
    arr = arr.reshape(-1) if arr.ndim == 2 and 1 in arr.shape else arr
    if arr.ndim != 1:
        raise DimensionError(f"{name} must be a vector, got an array of shape {arr.shape}")
    if size is not None and arr.shape[0] != size:
        raise DimensionError(f"{name} must have length {size}, got {arr.shape[0]}")
    bad = np.isnan(arr) if allow_inf else ~np.isfinite(arr)
    if np.any(bad):
        what = "NaN" if allow_inf else "NaN or infinite"
        raise ValidationError(
            f"{name} contains {what} entries at indices {np.flatnonzero(bad).tolist()}"
        )
    return arr


def positive_int(value: Any, name: str, minimum: int = 1) -> int:
    """Return ``value`` as an int ≥ ``minimum``; reject bools, floats with fractions, etc."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValidationError(f"{name} must be an integer ≥ {minimum}, got {value!r}")
    if value < minimum:
        raise ValidationError(f"{name} must be an integer ≥ {minimum}, got {value}")
    return int(value)


def positive_float(value: Any, name: str, *, allow_zero: bool = False) -> float:
    """Return ``value`` as a finite float > 0 (or ≥ 0 with ``allow_zero``)."""
    if isinstance(value, (str, bytes, complex, np.complexfloating)):
        raise ValidationError(f"{name} must be a real number, got {describe(value)}")
    try:
        v = float(value)
    except Exception as exc:  # any failing __float__ (ArithmeticError, ...): a typed error
        raise ValidationError(
            f"{name} must be a number, got {describe(value)} ({type(exc).__name__})"
        ) from None
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = "≥ 0" if allow_zero else "> 0"
        raise ValidationError(f"{name} must be a finite number {bound}, got {describe(value)}")
    return v


def one_of(value: Any, name: str, allowed: Iterable[Any]) -> Any:
    """Return ``value`` if it is in ``allowed``, else raise listing the allowed values."""
    allowed = tuple(allowed)
    if value not in allowed:
        raise ValidationError(f"{name} must be one of {list(allowed)}, got {value!r}")
    return value


def check_psd(mat: np.ndarray, name: str, *, strict: bool = False, tol: float = 1e-10) -> None:
    """Raise ValidationError unless ``mat`` is symmetric positive (semi)definite."""
    if mat.shape[0] != mat.shape[1]:
        raise DimensionError(f"{name} must be square, got shape {mat.shape}")
    scale = max(1.0, float(np.max(np.abs(mat))) if mat.size else 1.0)
    if not np.allclose(mat, mat.T, atol=tol * scale):
        raise ValidationError(f"{name} must be symmetric")
    if mat.size == 0:
        return
    eig_min = float(np.linalg.eigvalsh(0.5 * (mat + mat.T)).min())
    if strict and eig_min <= tol * scale:
        raise ValidationError(
            f"{name} must be positive definite, smallest eigenvalue is {eig_min:.3g}"
        )
    if not strict and eig_min < -tol * scale:
        raise ValidationError(
            f"{name} must be positive semidefinite, smallest eigenvalue is {eig_min:.3g}"
        )


def to_float_array(value: Any, name: str) -> np.ndarray:
    """Return ``np.asarray(value, float)``, with a ValidationError naming ``name`` otherwise.

    Complex, non-numeric and text input are rejected: numpy would raise a bare TypeError or
    ValueError, silently drop the imaginary part, or parse ``"0.5"`` (also bytes, and arrays of
    dtype str or object holding strings) as the number 0.5.
    """
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return np.asarray(value, dtype=float)
    if isinstance(value, (str, bytes)):
        raise ValidationError(f"{name} must be numeric, got the text {value!r}")
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError):  # ragged nested lists: numpy cannot even build them
        raise ValidationError(
            f"{name} must be a numeric array with rows of equal length, got {describe(value)}"
        ) from None
    except Exception as exc:  # an __array__ or __len__ that raises
        raise ValidationError(
            f"{name} must be a numeric array, got {describe(value)} ({type(exc).__name__})"
        ) from None
    if raw.dtype.kind in "US" or (
        raw.dtype.kind == "O" and any(isinstance(v, (str, bytes)) for v in raw.flat)
    ):
        raise ValidationError(f"{name} must be numeric, got text in {describe(value)}")
    if np.iscomplexobj(raw) or (
        raw.dtype.kind == "O"
        and any(isinstance(v, (complex, np.complexfloating)) for v in raw.flat)
    ):
        raise ValidationError(f"{name} must be real, got complex values {describe(value)}")
    try:
        return np.asarray(raw, dtype=float)
    except Exception as exc:  # any failing __float__ of an element (ArithmeticError, ...)
        raise ValidationError(
            f"{name} must be numeric, got {describe(value)} ({type(exc).__name__}: {exc})"
        ) from None


def describe(value: Any, limit: int = 200) -> str:
    """``repr(value)`` cut to ``limit`` characters, safe for objects whose ``__repr__`` raises."""
    try:
        text = repr(value)
    except Exception:
        text = f"<{type(value).__name__} object>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _fmt_shape(shape: tuple[int | None, int | None]) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"


_isfinite = np.isfinite
_all_true = np.logical_and.reduce  # ndarray.all() without the method's Python wrapper


def all_finite(*arrays: Any) -> bool:
    """True when every entry of every array is finite.

    One elementwise test and one reduction per array, no error-state context (which costs
    more than the test itself on the small arrays of a controller step).
    """
    return all(bool(_all_true(_isfinite(a), axis=None)) for a in arrays)
