"""Optional compiled Hildreth iteration (all sweeps and infeasibility tests in one C call)."""

from __future__ import annotations

import ctypes
from functools import lru_cache

import numpy as np

from mpc_casadi.core.c_kernel import load_kernel

#: The whole Hildreth iteration in C, operation for operation the same as
#: ``HildrethBackend._sweeps_python``: λᵢ ← max(0, λᵢ − ω(Kᵢ + gᵢ)/Hᵢᵢ) over the rows in order
#: (the product by ω is skipped when ω = 1, so the paper's iterates are bit-identical), g = Hλ
#: updated row by row when λᵢ changes; stop when Σ(Δλ)² < tol (status 1), when it is not finite
#: (2), when every ``check_every`` sweeps (and at the cap) the sweep's increment d = max(Δλ, 0)
#: is a Farkas certificate ‖Ḡᵀd‖∞ ≤ ε‖d‖∞, h̄ᵀd < −ε‖d‖∞ (3), or — with ``settle`` > 0 — when
#: no λᵢ has changed between zero and positive for ``settle`` sweeps or sweep ``next_try`` is
#: reached (4: the caller then tries to finish on the detected set), or when ``time_limit`` > 0
#: seconds have passed in this call (5, checked after each sweep). Status 0: the sweep cap.
#: All arrays are bound once in a workspace struct; compiled with ``-ffp-contract=off`` so no
#: fused multiply-add changes the rounding.
SOURCE = r"""
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <time.h>
typedef struct {
    int m, n, nrows, max_iter, check_every, settle, next_try;
    const double *H, *diag, *G, *hfin, *K;
    const int *rows;
    double *lam, *g, *before, *gtd;
    double tol, infeas_tol, omega, time_limit;
    int it, status;
    double d2;
    double *L, *lam_a, *fin;
    int *act, *cand;
    double finish_tol;
} mpc_casadi_hildreth_ws;

static int is_certificate(mpc_casadi_hildreth_ws *w)
{
    int i, j;
    double size = 0.0, hd = 0.0, gmax = 0.0;
    for (j = 0; j < w->n; ++j) {
        w->gtd[j] = 0.0;
    }
    for (i = 0; i < w->m; ++i) {
        double d = w->lam[i] - w->before[i];
        if (d > 0.0) {
            const double *Gi = w->G + (long)i * w->n;
            if (d > size) {
                size = d;
            }
            hd += w->hfin[i] * d;
            for (j = 0; j < w->n; ++j) {
                w->gtd[j] += Gi[j] * d;
            }
        }
    }
    if (!(size > 0.0)) {
        return 0;
    }
    for (j = 0; j < w->n; ++j) {
        double a = fabs(w->gtd[j]);
        if (a > gmax) {
            gmax = a;
        }
    }
    return gmax <= w->infeas_tol * size && hd < -w->infeas_tol * size;
}

int mpc_casadi_hildreth_solve(mpc_casadi_hildreth_ws *w)
{
    const int m = w->m;
    const double *H = w->H, *K = w->K, *diag = w->diag;
    const int *rows = w->rows;
    double *lam = w->lam, *g = w->g;
    const double omega = w->omega;
    int s, r, j, steady = 0;
    struct timespec t0, t1;
    if (w->time_limit > 0.0) {
        clock_gettime(CLOCK_MONOTONIC, &t0);
    }
    for (s = w->it + 1; s <= w->max_iter; ++s) {
        int testing = (s % w->check_every == 0) || s == w->max_iter;
        int crossed = 0;
        double d2 = 0.0;
        if (testing) {
            for (j = 0; j < m; ++j) {
                w->before[j] = lam[j];
            }
        }
        for (r = 0; r < w->nrows; ++r) {
            int i = rows[r];
            double li = lam[i];
            double step = (K[i] + g[i]) / diag[i];
            double nw, d;
            if (omega != 1.0) {
                step = omega * step;
            }
            nw = li - step;
            if (nw < 0.0) {
                nw = 0.0;
            }
            d = nw - li;
            if (d != 0.0) {
                const double *Hi = H + (long)i * m;
                crossed |= (li > 0.0) != (nw > 0.0);
                lam[i] = nw;
                d2 += d * d;
                for (j = 0; j < m; ++j) {
                    g[j] = g[j] + d * Hi[j];
                }
            }
        }
        w->d2 = d2;
        w->it = s;
        if (d2 < w->tol) {
            w->status = 1;
            return s;
        }
        if (d2 != d2 || d2 == HUGE_VAL) {
            w->status = 2;
            return s;
        }
        if (testing && is_certificate(w)) {
            w->status = 3;
            return s;
        }
        steady = crossed ? 0 : steady + 1;
        if (w->settle > 0 && (steady >= w->settle || s >= w->next_try)) {
            w->status = 4;
            return s;
        }
        if (w->time_limit > 0.0 && s < w->max_iter) {
            clock_gettime(CLOCK_MONOTONIC, &t1);
            if ((double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec)
                >= w->time_limit) {
                w->status = 5;
                return s;
            }
        }
    }
    w->status = 0;
    return w->it;
}

/* Row k of the Cholesky factor L (n x n, row-major) of H over act[0..k-1] and i; 0 when row i
   is dependent (pivot <= 1e-10 H_ii). */
static int chol_add(const mpc_casadi_hildreth_ws *w, const int *act, int k, int i)
{
    const int m = w->m, n = w->n;
    double *L = w->L;
    double hii = w->H[(long)i * m + i];
    double piv = hii;
    int a, b;
    for (a = 0; a < k; ++a) {
        double c = w->H[(long)act[a] * m + i];
        for (b = 0; b < a; ++b) {
            c = c - L[a * n + b] * L[k * n + b];
        }
        c = c / L[a * n + a];
        L[k * n + a] = c;
        piv = piv - c * c;
    }
    if (!(piv > 1e-10 * hii)) {
        return 0;
    }
    L[k * n + k] = sqrt(piv);
    return 1;
}

/* Finish on the set detected in lam: see HildrethBackend._finish (the same operations in the
   same order). Returns the size of the accepted set (fin = its multipliers), 0 on failure. */
int mpc_casadi_hildreth_finish(mpc_casadi_hildreth_ws *w)
{
    const int m = w->m, n = w->n;
    const double *H = w->H, *K = w->K, *lam = w->lam;
    double *L = w->L, *v = w->lam_a;
    int *act = w->act, *cand = w->cand;
    int nc = 0, k = 0, r, a, b, it;
    double kmax = 0.0, tol;
    for (r = 0; r < w->nrows; ++r) {      /* positive multipliers, largest first (stable) */
        int i = w->rows[r], pos;
        double ak = fabs(K[i]);
        if (r == 0 || ak > kmax) {
            kmax = ak;
        }
        if (!(lam[i] > 0.0)) {
            continue;
        }
        pos = nc;
        while (pos > 0 && lam[cand[pos - 1]] < lam[i]) {
            cand[pos] = cand[pos - 1];
            --pos;
        }
        cand[pos] = i;
        ++nc;
    }
    tol = w->finish_tol * (1.0 + kmax);   /* finish_tol is relative to 1 + max |K_rows| */
    for (r = 0; r < nc && k < n; ++r) {
        if (chol_add(w, act, k, cand[r])) {
            act[k++] = cand[r];
        }
    }
    if (k == 0) {
        return 0;
    }
    for (it = 0; it < 4 * n + 4; ++it) {
        int worst = -1, amin = 0;
        double smin = 0.0;
        for (a = 0; a < k; ++a) {         /* H_AA v = -K_A with L: forward, then backward */
            double s = -K[act[a]];
            for (b = 0; b < a; ++b) {
                s = s - L[a * n + b] * v[b];
            }
            v[a] = s / L[a * n + a];
        }
        for (a = k - 1; a >= 0; --a) {
            double s = v[a];
            for (b = a + 1; b < k; ++b) {
                s = s - L[b * n + a] * v[b];
            }
            v[a] = s / L[a * n + a];
        }
        for (a = 1; a < k; ++a) {
            if (v[a] < v[amin]) {
                amin = a;
            }
        }
        if (!(v[amin] > 0.0)) {           /* drop the most negative multiplier, refactor */
            for (a = amin; a < k - 1; ++a) {
                act[a] = act[a + 1];
            }
            --k;
            if (k == 0) {
                return 0;
            }
            for (a = 0; a < k; ++a) {
                if (!chol_add(w, act, a, act[a])) {
                    return 0;
                }
            }
            continue;
        }
        for (r = 0; r < w->nrows; ++r) {  /* slack of every row in use: (H_A v + K)_j */
            int j = w->rows[r];
            double s = K[j];
            for (a = 0; a < k; ++a) {
                s = s + H[(long)j * m + act[a]] * v[a];
            }
            if (worst < 0 || s < smin) {
                worst = j;
                smin = s;
            }
        }
        if (smin >= -tol) {
            for (r = 0; r < m; ++r) {
                w->fin[r] = 0.0;
            }
            for (a = 0; a < k; ++a) {
                w->fin[act[a]] = v[a];
            }
            return k;
        }
        for (a = 0; a < k; ++a) {
            if (act[a] == worst) {
                return 0;
            }
        }
        if (k >= n) {                     /* a full set: worst replaces the smallest multiplier */
            for (a = amin; a < k - 1; ++a) {
                act[a] = act[a + 1];
            }
            --k;
            for (a = 0; a < k; ++a) {
                if (!chol_add(w, act, a, act[a])) {
                    return 0;
                }
            }
        }
        if (!chol_add(w, act, k, worst)) {
            return 0;
        }
        act[k++] = worst;
    }
    return 0;
}
"""

_D = ctypes.POINTER(ctypes.c_double)
_I = ctypes.POINTER(ctypes.c_int)


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The compiled kernel, built once per machine into the cache folder; None when unavailable.

    Set ``MPC_CASADI_PURE_PYTHON=1`` to disable it. Without a C compiler (``cc``/``gcc``) or if
    the build fails the backend silently uses the pure-Python sweep, which gives the same numbers.
    """
    return load_kernel(
        SOURCE, "hildreth_solve", ("mpc_casadi_hildreth_solve", "mpc_casadi_hildreth_finish")
    )


class Workspace(ctypes.Structure):
    """The C ``mpc_casadi_hildreth_ws``: sizes, settings, pointers, and the run's outcome."""

    _fields_ = [
        *(
            (f, ctypes.c_int)
            for f in ("m", "n", "nrows", "max_iter", "check_every", "settle", "next_try")
        ),
        *((f, _D) for f in ("H", "diag", "G", "hfin", "K")),
        ("rows", _I),
        *((f, _D) for f in ("lam", "g", "before", "gtd")),
        *((f, ctypes.c_double) for f in ("tol", "infeas_tol", "omega", "time_limit")),
        ("it", ctypes.c_int),
        ("status", ctypes.c_int),
        ("d2", ctypes.c_double),
        *((f, _D) for f in ("L", "lam_a", "fin")),
        *((f, _I) for f in ("act", "cand")),
        ("finish_tol", ctypes.c_double),
    ]


class SolveKernel:
    """One problem's compiled iteration: every array allocated and bound once, at setup.

    Per solve the caller fills the buffers :attr:`K`, :attr:`hfin`, :attr:`lam`, :attr:`g` and
    the first ``nrows`` entries of :attr:`rows` in place, then calls :meth:`run` — one C call
    for all sweeps and infeasibility tests.
    """

    def __init__(
        self,
        lib: ctypes.CDLL,
        H: np.ndarray,
        diag: np.ndarray,
        G: np.ndarray,
        *,
        max_iter: int,
        check_every: int,
        tol: float,
        infeas_tol: float,
        omega: float,
    ) -> None:
        self._fn = lib.mpc_casadi_hildreth_solve
        self._finish = lib.mpc_casadi_hildreth_finish
        m, n = G.shape
        self.H = np.ascontiguousarray(H, dtype=np.float64)
        self.diag = np.ascontiguousarray(diag, dtype=np.float64)
        self.G = np.ascontiguousarray(G, dtype=np.float64)
        self.K = np.zeros(m)
        self.hfin = np.zeros(m)
        self.lam = np.zeros(m)
        self.g = np.zeros(m)
        self.before = np.zeros(m)
        self.gtd = np.zeros(max(n, 1))
        self.rows = np.zeros(max(m, 1), dtype=np.intc)
        self.L = np.zeros(max(n * n, 1))
        self.lam_a = np.zeros(max(n, 1))
        self.fin = np.zeros(max(m, 1))
        self.act = np.zeros(max(n, 1), dtype=np.intc)
        self.cand = np.zeros(max(m, 1), dtype=np.intc)
        ws = Workspace(m=m, n=n, max_iter=max_iter, check_every=check_every, tol=tol,
                       infeas_tol=infeas_tol, omega=omega)
        for name in ("H", "diag", "G", "hfin", "K", "lam", "g", "before", "gtd", "L", "lam_a",
                     "fin"):
            setattr(ws, name, getattr(self, name).ctypes.data_as(_D))
        for name in ("rows", "act", "cand"):
            setattr(ws, name, getattr(self, name).ctypes.data_as(_I))
        self.ws = ws
        self._ref = ctypes.c_void_p(ctypes.addressof(ws))

    def run(
        self, nrows: int, start: int, settle: int, next_try: int, time_left: float
    ) -> tuple[int, int, float]:
        """Sweep on from sweep ``start``; return (total sweeps, status 0–5, last Σ(Δλ)²).

        ``time_left``: seconds this call may take (0: no limit; status 5 when used up).
        """
        ws = self.ws
        ws.time_limit = time_left
        ws.nrows = nrows
        ws.it = start
        ws.settle = settle
        ws.next_try = next_try
        self._fn(self._ref)
        return ws.it, ws.status, ws.d2

    def finish(self, tol: float) -> int:
        """Finish on the set detected in :attr:`lam` (rows of the last :meth:`run`).

        ``tol`` is relative: a row passes when its slack ≥ −tol·(1 + max |K| over the rows).
        Returns the size of the accepted set, its multipliers in :attr:`fin`; 0 when the
        finishing point fails the KKT test.
        """
        self.ws.finish_tol = tol
        return self._finish(self._ref)
