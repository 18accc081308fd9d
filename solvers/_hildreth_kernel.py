"""Optional compiled Gauss–Seidel sweep for the Hildreth backend (same operations, C speed)."""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

#: The sweep in C, operation for operation the same as ``HildrethBackend._sweeps_python``:
#: λᵢ ← max(0, λᵢ − (Kᵢ + gᵢ)/Hᵢᵢ) over the rows in order, g = Hλ updated row by row when λᵢ
#: changes, stop when Σ(Δλ)² < tol (status 1) or it is not finite (status 2). Compiled with
#: ``-ffp-contract=off`` so no fused multiply-add changes the rounding.
SOURCE = r"""
#include <math.h>
int mpc_casadi_hildreth_sweeps(int m, const double *H, const double *K, const double *diag,
                               const int *rows, int nrows, double *lam, double *g,
                               int n_sweeps, double tol, double *d2_out, int *status)
{
    int s, r, j;
    for (s = 1; s <= n_sweeps; ++s) {
        double d2 = 0.0;
        for (r = 0; r < nrows; ++r) {
            int i = rows[r];
            double li = lam[i];
            double nw = li - (K[i] + g[i]) / diag[i];
            double d;
            if (nw < 0.0) {
                nw = 0.0;
            }
            d = nw - li;
            if (d != 0.0) {
                const double *Hi = H + (long)i * m;
                lam[i] = nw;
                d2 += d * d;
                for (j = 0; j < m; ++j) {
                    g[j] = g[j] + d * Hi[j];
                }
            }
        }
        *d2_out = d2;
        if (d2 < tol) {
            *status = 1;
            return s;
        }
        if (d2 != d2 || d2 == HUGE_VAL) {
            *status = 2;
            return s;
        }
    }
    *status = 0;
    return n_sweeps;
}
"""

_D = ctypes.POINTER(ctypes.c_double)
_I = ctypes.POINTER(ctypes.c_int)


def _cache_dir() -> Path:
    root = os.environ.get("MPC_CASADI_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "mpc_casadi"
    )
    return Path(root)


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The compiled kernel, built once per machine into the cache folder; None when unavailable.

    Set ``MPC_CASADI_PURE_PYTHON=1`` to disable it. Without a C compiler (``cc``/``gcc``) or if
    the build fails the backend silently uses the pure-Python sweep, which gives the same numbers.
    """
    if os.environ.get("MPC_CASADI_PURE_PYTHON"):
        return None
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        return None
    digest = hashlib.sha256(SOURCE.encode()).hexdigest()[:16]
    target = _cache_dir() / f"hildreth_sweeps_{digest}.so"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                src = Path(tmp) / "sweeps.c"
                src.write_text(SOURCE)
                out = Path(tmp) / target.name
                subprocess.run(
                    [
                        cc,
                        "-std=c99",
                        "-O2",
                        "-ffp-contract=off",
                        "-fPIC",
                        "-shared",
                        str(src),
                        "-o",
                        str(out),
                    ],
                    check=True,
                    capture_output=True,
                    timeout=60,
                )
                os.replace(out, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError):
        return None
    fn = lib.mpc_casadi_hildreth_sweeps
    fn.argtypes = [
        ctypes.c_int,
        _D,
        _D,
        _D,
        _I,
        ctypes.c_int,
        _D,
        _D,
        ctypes.c_int,
        ctypes.c_double,
        _D,
        _I,
    ]
    fn.restype = ctypes.c_int
    return lib


class SweepKernel:
    """Bound arguments of one problem's sweeps (H, K, diag, rows) and the running λ and g."""

    def __init__(
        self,
        lib: ctypes.CDLL,
        H: np.ndarray,
        K: np.ndarray,
        diag: np.ndarray,
        rows: np.ndarray,
        lam: np.ndarray,
        g: np.ndarray,
    ) -> None:
        self._fn = lib.mpc_casadi_hildreth_sweeps
        self.H = np.ascontiguousarray(H, dtype=np.float64)
        self.K = np.ascontiguousarray(K, dtype=np.float64)
        self.diag = np.ascontiguousarray(diag, dtype=np.float64)
        self.rows = np.ascontiguousarray(rows, dtype=np.intc)
        self.lam = np.ascontiguousarray(lam, dtype=np.float64)
        self.g = np.ascontiguousarray(g, dtype=np.float64)
        self._d2 = ctypes.c_double(0.0)
        self._status = ctypes.c_int(0)

    def run(self, n_sweeps: int, tol: float) -> tuple[int, int, float]:
        """Run up to ``n_sweeps`` sweeps; return (sweeps done, status 0/1/2, last Σ(Δλ)²)."""
        done = self._fn(
            self.H.shape[0],
            self.H.ctypes.data_as(_D),
            self.K.ctypes.data_as(_D),
            self.diag.ctypes.data_as(_D),
            self.rows.ctypes.data_as(_I),
            self.rows.shape[0],
            self.lam.ctypes.data_as(_D),
            self.g.ctypes.data_as(_D),
            n_sweeps,
            tol,
            ctypes.byref(self._d2),
            ctypes.byref(self._status),
        )
        return done, self._status.value, self._d2.value
