"""Optional compiled QPProblem.residuals: one C call on buffers bound once per problem structure."""

from __future__ import annotations

import ctypes
from functools import lru_cache
from typing import Any

import numpy as np

from mpc_casadi.core.c_kernel import load_kernel

#: :meth:`QPProblem.residuals` in C, test for test the same as the Python code (``max(a, b)``
#: keeps ``a`` unless ``b > a``, as Python's; ``amax`` propagates NaN, as ``np.abs(v).max()``;
#: an infinite ``h``/``lb``/``ub`` entry is left out of the scales, the gap and the
#: complementarity, and a multiplier on it counts as a sign violation). Also returns the two
#: scales :meth:`QPBackend._verified` caps the tests with: ‖h, b, lb, ub‖∞ over the finite entries
#: and ‖q‖∞. Structure used: a row product keeps four partial sums (no latency-bound chain),
#: Gᵀz and Aᵀy skip zero multipliers (exact zeros: an active-set answer costs only its active
#: rows). Compiled with ``-ffp-contract=off``; the numbers agree with NumPy's (BLAS) to rounding.
SOURCE = r"""
#include <math.h>
typedef struct {
    int n, mG, mA, has_lb, has_ub, has_z, has_y, has_zb;
    const double *P, *G, *A;
    const double *q, *h, *b, *lb, *ub, *x, *z, *y, *zb;
    double *Px, *grad, *Gx, *Gtz;
    double *out;
} mpc_casadi_residual_ws;

static double maxr(double a, double b) { return b > a ? b : a; }

static double amax(int n, const double *v)
{
    int i;
    double m = 0.0;
    for (i = 0; i < n; ++i) {
        double a = fabs(v[i]);
        if (a != a) return a;
        if (a > m) m = a;
    }
    return m;
}

/* largest finite |v_i| (NaN propagates, as _finite_amax) */
static double finite_amax(int n, const double *v)
{
    int i;
    double m = 0.0;
    for (i = 0; i < n; ++i) {
        double a = fabs(v[i]);
        if (a != a) return a;
        if (a != HUGE_VAL && a > m) m = a;
    }
    return m;
}

static int all_finite(int n, const double *v)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) return 0;
    }
    return 1;
}

/* np.max: NaN propagates */
static double vmax(int n, const double *v)
{
    int i;
    double m = -HUGE_VAL;
    for (i = 0; i < n; ++i) {
        if (v[i] != v[i]) return v[i];
        if (v[i] > m) m = v[i];
    }
    return m;
}

static double vmin(int n, const double *v)
{
    int i;
    double m = HUGE_VAL;
    for (i = 0; i < n; ++i) {
        if (v[i] != v[i]) return v[i];
        if (v[i] < m) m = v[i];
    }
    return m;
}

/* rows times x with four partial sums per row (not one latency-bound chain) */
static void gemv(int m, int n, const double *M, const double *x, double *out)
{
    int i, j;
    for (i = 0; i < m; ++i) {
        const double *Mi = M + (long)i * n;
        double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
        for (j = 0; j + 3 < n; j += 4) {
            s0 += Mi[j] * x[j];
            s1 += Mi[j + 1] * x[j + 1];
            s2 += Mi[j + 2] * x[j + 2];
            s3 += Mi[j + 3] * x[j + 3];
        }
        for (; j < n; ++j) s0 += Mi[j] * x[j];
        out[i] = (s0 + s1) + (s2 + s3);
    }
}

static void gemv_t(int m, int n, const double *M, const double *v, double *out)
{
    int i, j;
    for (j = 0; j < n; ++j) out[j] = 0.0;
    for (i = 0; i < m; ++i) {
        const double *Mi = M + (long)i * n;
        double vi = v[i];
        if (vi == 0.0) continue; /* exact zeros (M is finite): inactive rows cost nothing */
        for (j = 0; j < n; ++j) out[j] += Mi[j] * vi;
    }
}

/* the bound part of the z_box terms: slack_sign * (bound - x), mult = max/min(zb, 0) */
static void box_terms(const mpc_casadi_residual_ws *w, const double *bound, int upper,
                      double *gap, double *g_scale, double *compl, double *sign)
{
    int i, n = w->n, fin_all = all_finite(n, bound);
    double term = 0.0, c = 0.0, s = 0.0, cm;
    for (i = 0; i < n; ++i) {
        double zb = w->zb[i];
        double mult = upper ? (zb > 0.0 || zb != zb ? zb : 0.0) : (zb < 0.0 || zb != zb ? zb : 0.0);
        if (isfinite(bound[i])) {
            term += bound[i] * mult;
        }
    }
    *gap += term;
    *g_scale = maxr(*g_scale, fabs(term));
    cm = 0.0;
    for (i = 0; i < n; ++i) {
        double zb = w->zb[i];
        double mult = upper ? (zb > 0.0 || zb != zb ? zb : 0.0) : (zb < 0.0 || zb != zb ? zb : 0.0);
        if (fin_all || isfinite(bound[i])) {
            double a = fabs(mult * ((upper ? 1.0 : -1.0) * (bound[i] - w->x[i])));
            if (a != a) { cm = a; break; }
            if (a > cm) cm = a;
        }
    }
    c = cm;
    *compl = maxr(*compl, c);
    if (!fin_all) {
        cm = 0.0;
        for (i = 0; i < n; ++i) {
            double zb = w->zb[i];
            double mult = upper ? (zb > 0.0 || zb != zb ? zb : 0.0)
                                : (zb < 0.0 || zb != zb ? zb : 0.0);
            if (!isfinite(bound[i])) {
                double a = fabs(mult);
                if (a != a) { cm = a; break; }
                if (a > cm) cm = a;
            }
        }
        s = cm;
        *sign = maxr(*sign, s);
    }
}

/* out: primal, dual, gap, objective, compl, sign, z_sign, p_scale, d_scale, g_scale,
 * data_norm (finite |h, b, lb, ub|), q_norm; returns 0, or 1 for a non-finite x */
int mpc_casadi_residuals(mpc_casadi_residual_ws *w)
{
    int i, n = w->n;
    double primal = 0.0, xPx = 0.0, qx = 0.0, gap, p_scale = 0.0, d_scale, g_scale;
    double compl = 0.0, sign = 0.0, z_sign = 0.0, data_norm = 0.0;
    double *o = w->out;
    data_norm = maxr(data_norm, finite_amax(w->mG, w->h));
    data_norm = maxr(data_norm, finite_amax(w->mA, w->b));
    if (w->has_lb) data_norm = maxr(data_norm, finite_amax(n, w->lb));
    if (w->has_ub) data_norm = maxr(data_norm, finite_amax(n, w->ub));
    o[10] = data_norm;
    o[11] = amax(n, w->q);
    if (!all_finite(n, w->x)) return 1;
    gemv(n, n, w->P, w->x, w->Px);
    for (i = 0; i < n; ++i) {
        xPx += w->x[i] * w->Px[i];
        qx += w->q[i] * w->x[i];
        w->grad[i] = w->Px[i] + w->q[i];
    }
    gap = xPx + qx;
    d_scale = maxr(amax(n, w->Px), o[11]);
    g_scale = maxr(fabs(xPx), fabs(qx));
    if (w->mG > 0) {
        int m = w->mG, fin_all = all_finite(m, w->h);
        double smin = HUGE_VAL;
        gemv(m, n, w->G, w->x, w->Gx);
        for (i = 0; i < m; ++i) {
            double s = w->h[i] - w->Gx[i];
            if (s < smin) smin = s;
        }
        primal = maxr(primal, -smin);
        p_scale = maxr(p_scale, maxr(amax(m, w->Gx), finite_amax(m, w->h)));
        if (w->has_z) {
            const double *z = w->z;
            double zmin = vmin(m, z);
            int any = 0;
            z_sign = -zmin;
            for (i = 0; i < m; ++i) {
                if (z[i] != 0.0) { any = 1; break; }
            }
            if (z_sign < 0.0 || any) {
                double hz = 0.0, cm = 0.0, sm = 0.0;
                gemv_t(m, n, w->G, z, w->Gtz);
                for (i = 0; i < n; ++i) w->grad[i] += w->Gtz[i];
                d_scale = maxr(d_scale, amax(n, w->Gtz));
                for (i = 0; i < m; ++i) {
                    if (fin_all || isfinite(w->h[i])) hz += w->h[i] * z[i];
                }
                gap += hz;
                g_scale = maxr(g_scale, fabs(hz));
                for (i = 0; i < m; ++i) {
                    if (fin_all || isfinite(w->h[i])) {
                        double a = fabs(z[i] * (w->h[i] - w->Gx[i]));
                        if (a != a) { cm = a; break; }
                        if (a > cm) cm = a;
                    }
                }
                compl = maxr(compl, cm);
                if (!fin_all) {
                    for (i = 0; i < m; ++i) {
                        if (!isfinite(w->h[i])) {
                            double a = fabs(z[i]);
                            if (a != a) { sm = a; break; }
                            if (a > sm) sm = a;
                        }
                    }
                    sign = maxr(sign, sm);
                }
            }
            sign = maxr(sign, z_sign);
        }
    }
    if (w->mA > 0) {
        int m = w->mA;
        double r = 0.0;
        gemv(m, n, w->A, w->x, w->Gx);
        for (i = 0; i < m; ++i) {
            double a = fabs(w->Gx[i] - w->b[i]);
            if (a != a) { r = a; break; }
            if (a > r) r = a;
        }
        primal = maxr(primal, r);
        p_scale = maxr(p_scale, maxr(amax(m, w->Gx), amax(m, w->b)));
        if (w->has_y) {
            double by = 0.0;
            gemv_t(m, n, w->A, w->y, w->Gtz);
            for (i = 0; i < n; ++i) w->grad[i] += w->Gtz[i];
            d_scale = maxr(d_scale, amax(n, w->Gtz));
            for (i = 0; i < m; ++i) by += w->b[i] * w->y[i];
            gap += by;
            g_scale = maxr(g_scale, fabs(by));
        }
    }
    if (w->has_lb || w->has_ub) p_scale = maxr(p_scale, amax(n, w->x));
    if (w->has_lb) {
        for (i = 0; i < n; ++i) w->Gtz[i] = w->lb[i] - w->x[i];
        primal = maxr(primal, vmax(n, w->Gtz));
        p_scale = maxr(p_scale, finite_amax(n, w->lb));
    }
    if (w->has_ub) {
        for (i = 0; i < n; ++i) w->Gtz[i] = w->x[i] - w->ub[i];
        primal = maxr(primal, vmax(n, w->Gtz));
        p_scale = maxr(p_scale, finite_amax(n, w->ub));
    }
    if (w->has_zb && (w->has_lb || w->has_ub)) {
        int any = 0;
        for (i = 0; i < n; ++i) {
            if (w->zb[i] != 0.0) { any = 1; break; }
        }
        if (any) {
            double up_max = 0.0, lo_max = 0.0;
            for (i = 0; i < n; ++i) w->grad[i] += w->zb[i];
            d_scale = maxr(d_scale, amax(n, w->zb));
            if (w->has_ub) {
                box_terms(w, w->ub, 1, &gap, &g_scale, &compl, &sign);
            } else {
                for (i = 0; i < n; ++i) {
                    double zb = w->zb[i], mult = (zb > 0.0 || zb != zb) ? zb : 0.0;
                    double a = fabs(mult);
                    if (a != a) { up_max = a; break; }
                    if (a > up_max) up_max = a;
                }
                sign = maxr(sign, up_max);
            }
            if (w->has_lb) {
                box_terms(w, w->lb, 0, &gap, &g_scale, &compl, &sign);
            } else {
                for (i = 0; i < n; ++i) {
                    double zb = w->zb[i], mult = (zb < 0.0 || zb != zb) ? zb : 0.0;
                    double a = fabs(mult);
                    if (a != a) { lo_max = a; break; }
                    if (a > lo_max) lo_max = a;
                }
                sign = maxr(sign, lo_max);
            }
        }
    }
    o[0] = primal;
    o[1] = n ? amax(n, w->grad) : 0.0;
    o[2] = fabs(gap);
    o[3] = 0.5 * xPx + qx;
    o[4] = compl;
    o[5] = sign;
    o[6] = z_sign;
    o[7] = p_scale;
    o[8] = d_scale;
    o[9] = g_scale;
    return 0;
}
"""

_D = ctypes.POINTER(ctypes.c_double)
_VECTORS = ("q", "h", "b", "lb", "ub", "x", "z", "y", "zb")


class Workspace(ctypes.Structure):
    """The C ``mpc_casadi_residual_ws``: sizes, flags, pointers to bound buffers, outputs."""

    _fields_ = [
        *((f, ctypes.c_int) for f in ("n", "mG", "mA", "has_lb", "has_ub", "has_z", "has_y",
                                      "has_zb")),
        *((f, ctypes.c_void_p) for f in ("P", "G", "A")),
        *((f, _D) for f in (*_VECTORS, "Px", "grad", "Gx", "Gtz", "out")),
    ]


def _address(arr: np.ndarray) -> int:
    """The address of a C-contiguous float64 array's data (the cheapest way ctypes offers)."""
    try:
        return ctypes.addressof(ctypes.c_char.from_buffer(arr))
    except (TypeError, ValueError):  # read-only or empty buffers
        return int(arr.ctypes.data)


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The compiled kernel, built once per machine into the cache folder; None when unavailable.

    ``MPC_CASADI_PURE_PYTHON=1`` disables it; without a C compiler or when the build fails
    :meth:`QPProblem.residuals` uses its NumPy code (the same tests, equal to rounding).
    """
    return load_kernel(SOURCE, "qp_residuals", ("mpc_casadi_residuals",))


class ResidualKernel:
    """The residuals of one problem structure (P, G, A and which bounds exist) in one C call.

    Every vector buffer is allocated and bound once; per call the vectors are copied in, the C
    function runs, and the twelve outputs are read from one array. The matrices are read in
    place: a call on a problem whose P, G or A is not the matrix object bound last binds the
    new ones first (pointers only), so one kernel serves every problem of its structure — the
    copies :meth:`QPProblem.with_vectors` makes (same matrices) and the new QP of each NMPC
    step (:class:`~mpc_casadi.nmpc.transcription.MultipleShootingOCP` keeps one kernel). Not
    for concurrent use from threads.
    """

    def __init__(self, lib: ctypes.CDLL, P: np.ndarray, G: np.ndarray | None,
                 A: np.ndarray | None, has_lb: bool, has_ub: bool) -> None:
        self._fn = lib.mpc_casadi_residuals
        n = P.shape[0]
        mG = 0 if G is None else G.shape[0]
        mA = 0 if A is None else A.shape[0]
        self.n, self.mG, self.mA = n, mG, mA
        self.has_lb, self.has_ub = bool(has_lb), bool(has_ub)
        k = max(n, 1)
        self.buf = {
            "q": np.zeros(k), "h": np.zeros(max(mG, 1)), "b": np.zeros(max(mA, 1)),
            "lb": np.zeros(k), "ub": np.zeros(k), "x": np.zeros(k), "z": np.zeros(max(mG, 1)),
            "y": np.zeros(max(mA, 1)), "zb": np.zeros(k),
        }
        self._scratch = [np.zeros(k), np.zeros(k), np.zeros(max(mG, mA, 1)), np.zeros(k)]
        self.out = np.zeros(12)
        ws = Workspace(n=n, mG=mG, mA=mA, has_lb=int(has_lb), has_ub=int(has_ub))
        for name in _VECTORS:
            setattr(ws, name, self.buf[name].ctypes.data_as(_D))
        for name, arr in zip(("Px", "grad", "Gx", "Gtz"), self._scratch, strict=True):
            setattr(ws, name, arr.ctypes.data_as(_D))
        ws.out = self.out.ctypes.data_as(_D)
        self.ws = ws
        self._ref = ctypes.c_void_p(ctypes.addressof(ws))
        self._src: tuple[Any, Any, Any] = (None, None, None)
        self._bind(P, G, A)

    def serves(self, P: np.ndarray, G: np.ndarray | None, A: np.ndarray | None,
               has_lb: bool, has_ub: bool) -> bool:
        """True when a problem with these matrices and bounds has this kernel's structure."""
        return (P.shape == (self.n, self.n) and (0 if G is None else G.shape[0]) == self.mG
                and (0 if A is None else A.shape[0]) == self.mA
                and bool(has_lb) == self.has_lb and bool(has_ub) == self.has_ub)

    def _bind(self, P: np.ndarray, G: np.ndarray | None, A: np.ndarray | None) -> None:
        """Point the workspace at these matrices (contiguous float64 copies when they are not)."""
        ws = self.ws
        Pc = np.ascontiguousarray(P, dtype=np.float64)
        ws.P = _address(Pc)
        Gc = Ac = None
        if G is not None and self.mG:
            Gc = np.ascontiguousarray(G, dtype=np.float64)
            ws.G = _address(Gc)
        if A is not None and self.mA:
            Ac = np.ascontiguousarray(A, dtype=np.float64)
            ws.A = _address(Ac)
        self._held = (Pc, Gc, Ac)  # the bound data stays alive while bound
        self._src = (P, G, A)

    def run(self, p: Any, x: np.ndarray, z: Any, y: Any, z_box: Any) -> tuple[int, list[float]]:
        """Residuals of ``p`` (a problem of this structure) at the point; (flag, 12 numbers).

        ``flag`` is 1 for a non-finite ``x`` (only the two data norms are then set).

        Raises
        ------
        ValueError
            When a multiplier vector has the wrong length.

        """
        ws = self.ws
        buf = self.buf
        sP, sG, sA = self._src
        if p.P is not sP or p.G is not sG or p.A is not sA:
            self._bind(p.P, p.G, p.A)
        np.copyto(buf["x"], x)
        np.copyto(buf["q"], p.q)
        if self.mG:
            np.copyto(buf["h"], p.h)
        if self.mA:
            np.copyto(buf["b"], p.b)
        if ws.has_lb:
            np.copyto(buf["lb"], p.lb)
        if ws.has_ub:
            np.copyto(buf["ub"], p.ub)
        ws.has_z = self._mult("z", z, self.mG)
        ws.has_y = self._mult("y", y, self.mA)
        ws.has_zb = self._mult("zb", z_box, self.n if (ws.has_lb or ws.has_ub) else 0)
        flag = self._fn(self._ref)
        return flag, self.out.tolist()

    def _mult(self, name: str, v: Any, m: int) -> int:
        if v is None or m == 0:
            return 0
        if not (type(v) is np.ndarray and v.ndim == 1):
            v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape[0] != m:
            raise ValueError(f"{name} has length {v.shape[0]}, expected {m}")
        np.copyto(self.buf[name], v)
        return 1
