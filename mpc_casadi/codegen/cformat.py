"""Numeric arrays as C99 initialisers (exact for double, round-to-nearest for float)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from mpc_casadi.core.errors import CodegenError

PRECISIONS = ("double", "float")


def c_real(value: float, precision: str, real: str) -> str:
    """Return a C literal of ``value`` for the real type.

    Parameters
    ----------
    value
        The number (±inf allowed, NaN not).
    precision
        ``"double"`` (shortest round-trip repr, exact) or ``"float"`` (rounded to binary32,
        printed with 9 significant digits, which round-trips binary32).
    real
        Name of the C real typedef (used for infinities).

    """
    v = float(value)
    if v != v:
        raise CodegenError("NaN cannot be exported as a constant")
    if np.isinf(v):
        return f"((({real})INFINITY))" if v > 0 else f"(-(({real})INFINITY))"
    if precision == "float":
        f32 = float(np.float32(v))
        if np.isinf(f32):
            raise CodegenError(f"{v!r} overflows single precision")
        return f"{f32:.9e}f"
    text = repr(v)
    return text


def c_array(
    name: str, values: Iterable[float] | np.ndarray, precision: str, real: str, per_line: int = 4
) -> str:
    """Return a ``static const`` C array definition of the flattened (row-major) values."""
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 2 and 0 < arr.shape[1] <= 8:
        per_line = arr.shape[1]
    flat = arr.reshape(-1)
    if flat.size == 0:
        return f"static const {real} {name}[1] = {{0}}; /* empty */"
    items = [c_real(v, precision, real) for v in flat]
    lines = [", ".join(items[i : i + per_line]) for i in range(0, len(items), per_line)]
    body = ",\n    ".join(lines)
    return f"static const {real} {name}[{flat.size}] = {{\n    {body}\n}};"


def c_int_array(name: str, values: Iterable[int], ctype: str = "unsigned char") -> str:
    """Return a ``static const`` integer array definition."""
    items = [str(int(v)) for v in values]
    if not items:
        return f"static const {ctype} {name}[1] = {{0}}; /* empty */"
    lines = [", ".join(items[i : i + 16]) for i in range(0, len(items), 16)]
    body = ",\n    ".join(lines)
    return f"static const {ctype} {name}[{len(items)}] = {{\n    {body}\n}};"


def finite_array(name: str, arr: np.ndarray) -> np.ndarray:
    """Return ``arr`` as floats; raise :class:`CodegenError` naming it if an entry is not finite."""
    arr = np.asarray(arr, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise CodegenError(f"{name} has non-finite entries; cannot export it")
    return arr
