"""Optional compiled condensing of a linearised OCP: forward recursion and cost products in C."""

from __future__ import annotations

import ctypes
from functools import lru_cache

import numpy as np

from mpc_casadi.core.c_kernel import load_kernel

#: :meth:`MultipleShootingOCP.condensed`'s numerical core in C, product for product the same
#: as the NumPy code (each product ``Σ_k a_k b_k`` summed in ascending ``k``, the weights applied
#: to the same factor; the sums of BLAS may associate differently: the results agree to
#: rounding). It computes ``W_{i+1} = A_i W_i + E_i`` of the block ``[Γ | Ψ | c]`` node by node,
#: ``C_i W_i``, ``e0``, the Hessian ``Φᵀ Q Φ + H_u (+ Gxᵀ W_x Gx)``, the gradient part
#: ``Φᵀ Q e0 (+ Gxᵀ W_x e_x)``, ``Qz`` and ``Qr``. Structure used: node ``i+1`` depends on the
#: moves ``0 … cidx_i`` only, so the columns of later moves (exact zeros in the NumPy code)
#: are neither multiplied nor summed, nor are the exact zeros of ``A_i`` and ``C_i`` (finite
#: data: their products are zeros); the Hessian is summed on its upper triangle and mirrored.
#: Returns 1 (nothing trusted) when an input is not finite: the caller then runs the NumPy code.
SOURCE = r"""
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC optimize ("O3")
#endif
#include <math.h>
#include <string.h>
typedef struct {
    int N, nz, nu, ny, nx, nU, weigh;
    const int *cidx;
    const double *Qw, *Hu, *Wx, *xref;
    const double *A, *B, *a, *C, *y, *Z;
    double *W0;
    double *out;
    /* the input terms (with inputs = 1): gradient of the input cost added to qy, and the
     * right-hand sides of the input rows, h_i = (h0_i + gs_i u_prev[gk_i]) -
     * (s1_i U[c1_i] + s2_i U[c2_i]), written after Qr */
    int inputs, m_in;
    const int *c1, *c2, *gk;
    const double *s1, *s2, *gs, *h0, *Rbar, *Wubar, *uref, *U, *uprev;
    double *rd;
} mpc_casadi_condense_ws;

static int finite_all(long n, const double *v)
{
    long i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) return 0;
    }
    return 1;
}

/* out (contiguous): W (N, nz, ncol), CW (N, ny, ncol), e0 (N, ny), H (nU, nU), qy (nU),
 * Qz (nU, nz), Qr (nU, ny) */
int mpc_casadi_condense(mpc_casadi_condense_ws *w)
{
    const int N = w->N, nz = w->nz, nu = w->nu, ny = w->ny, nx = w->nx, nU = w->nU;
    const int ncol = nU + nz + 1;
    const long wsz = (long)nz * ncol, cwsz = (long)ny * ncol;
    double *W = w->out;
    double *CW = W + (long)N * wsz;
    double *e0 = CW + (long)N * cwsz;
    double *H = e0 + (long)N * ny;
    double *qy = H + (long)nU * nU;
    double *Qz = qy + nU;
    double *Qr = Qz + (long)nU * nz;
    int i, r, k, c, q, j, s;
    if (!finite_all((long)N * nz * nz, w->A) || !finite_all((long)N * nz * nu, w->B)
        || !finite_all((long)N * nz, w->a) || !finite_all((long)N * ny * nz, w->C)
        || !finite_all((long)N * ny, w->y) || !finite_all((long)(N + 1) * nz, w->Z))
        return 1;
    memset(H, 0, sizeof(double) * ((long)nU * nU + nU + (long)nU * nz + (long)nU * ny));
    for (i = 0; i < N; ++i) {
        const double *Ai = w->A + (long)i * nz * nz;
        const double *Bi = w->B + (long)i * nz * nu;
        const double *Ci = w->C + (long)i * ny * nz;
        const double *Wp = i == 0 ? w->W0 : W + (long)(i - 1) * wsz;
        double *Wi = W + (long)i * wsz;
        double *CWi = CW + (long)i * cwsz;
        const int mprev = i == 0 ? 0 : (w->cidx[i - 1] + 1) * nu;
        const int mcols = (w->cidx[i] + 1) * nu;
        const int bcol = w->cidx[i] * nu;
        /* W_{i+1} = A_i W_i + E_i on the columns that are not structurally zero */
        for (r = 0; r < nz; ++r) {
            double *row = Wi + (long)r * ncol;
            const double *Ar = Ai + (long)r * nz;
            for (c = 0; c < ncol; ++c) row[c] = 0.0;
            for (k = 0; k < nz; ++k) {
                const double ark = Ar[k];
                const double *Wk = Wp + (long)k * ncol;
                if (ark == 0.0) continue; /* exact zeros of the Jacobian add nothing */
                for (c = 0; c < mprev; ++c) row[c] += ark * Wk[c];
                for (c = nU; c < ncol; ++c) row[c] += ark * Wk[c];
            }
            for (k = 0; k < nu; ++k) row[bcol + k] = Bi[(long)r * nu + k] + row[bcol + k];
            row[ncol - 1] = w->a[(long)i * nz + r] + row[ncol - 1];
        }
        /* C_i W_{i+1}, e0 */
        for (q = 0; q < ny; ++q) {
            double *row = CWi + (long)q * ncol;
            const double *Cq = Ci + (long)q * nz;
            for (c = 0; c < ncol; ++c) row[c] = 0.0;
            for (k = 0; k < nz; ++k) {
                const double cqk = Cq[k];
                const double *Wk = Wi + (long)k * ncol;
                if (cqk == 0.0) continue;
                for (c = 0; c < mcols; ++c) row[c] += cqk * Wk[c];
                for (c = nU; c < ncol; ++c) row[c] += cqk * Wk[c];
            }
            e0[(long)i * ny + q] = w->y[(long)i * ny + q] + row[ncol - 1];
        }
        /* output terms: rank-one updates of the upper triangle of H, qy, Qz, Qr */
        for (q = 0; q < ny; ++q) {
            const double *row = CWi + (long)q * ncol;
            const double wq = w->Qw[(long)i * ny + q];
            const double e = e0[(long)i * ny + q];
            for (j = 0; j < mcols; ++j) {
                const double pj = row[j] * wq;
                double *Hj = H + (long)j * nU;
                double *Qzj = Qz + (long)j * nz;
                for (k = j; k < mcols; ++k) Hj[k] += pj * row[k];
                qy[j] += pj * e;
                for (s = 0; s < nz; ++s) Qzj[s] += pj * row[nU + s];
                Qr[(long)j * ny + q] += pj;
            }
        }
        if (w->weigh) {
            for (s = 0; s < nx; ++s) {
                const double *row = Wi + (long)s * ncol;
                const double ws_ = w->Wx[s];
                const double ex = (w->Z[(long)(i + 1) * nz + s] + row[ncol - 1]) - w->xref[s];
                for (j = 0; j < mcols; ++j) {
                    const double gj = row[j] * ws_;
                    double *Hj = H + (long)j * nU;
                    double *Qzj = Qz + (long)j * nz;
                    for (k = j; k < mcols; ++k) Hj[k] += gj * row[k];
                    qy[j] += gj * ex;
                    for (c = 0; c < nz; ++c) Qzj[c] += gj * row[nU + c];
                }
            }
        }
    }
    for (j = 0; j < nU; ++j) {
        for (k = j; k < nU; ++k) {
            const double v = H[(long)j * nU + k] + w->Hu[(long)j * nU + k];
            H[(long)j * nU + k] = v;
            H[(long)k * nU + j] = v;
        }
        for (q = 0; q < ny; ++q) Qr[(long)j * ny + q] = -Qr[(long)j * ny + q];
    }
    if (w->inputs) {
        /* the NumPy code's elementwise operations, in its order (no contraction): D U,
         * R (D U), Dᵀ R D U + W_u (U − u_ref), then the gathered rows */
        const double *U = w->U, *up = w->uprev;
        double *hin = Qr + (long)nU * ny;
        for (j = 0; j < nU; ++j)
            w->rd[j] = w->Rbar[j] * (j < nu ? U[j] - up[j] : U[j] - U[j - nu]);
        for (j = 0; j < nU; ++j) {
            double g = j < nU - nu ? w->rd[j] - w->rd[j + nu] : w->rd[j];
            g = g + w->Wubar[j] * (U[j] - w->uref[j]);
            qy[j] = qy[j] + g;
        }
        for (r = 0; r < w->m_in; ++r)
            hin[r] = (w->h0[r] + w->gs[r] * up[w->gk[r]])
                     - (w->s1[r] * U[w->c1[r]] + w->s2[r] * U[w->c2[r]]);
    }
    return 0;
}
"""

_D = ctypes.POINTER(ctypes.c_double)


class Workspace(ctypes.Structure):
    """The C ``mpc_casadi_condense_ws``: sizes, pointers to the bound buffers, the output."""

    _fields_ = [
        *((f, ctypes.c_int) for f in ("N", "nz", "nu", "ny", "nx", "nU", "weigh")),
        ("cidx", ctypes.POINTER(ctypes.c_int)),
        *((f, _D) for f in ("Qw", "Hu", "Wx", "xref", "A", "B", "a", "C", "y", "Z", "W0")),
        ("out", ctypes.c_void_p),
        ("inputs", ctypes.c_int), ("m_in", ctypes.c_int),
        *((f, ctypes.POINTER(ctypes.c_int)) for f in ("c1", "c2", "gk")),
        *((f, _D) for f in ("s1", "s2", "gs", "h0", "Rbar", "Wubar", "uref", "U", "uprev",
                            "rd")),
    ]


@lru_cache(maxsize=1)
def load() -> ctypes.CDLL | None:
    """The compiled kernel, built once per machine into the cache folder; None when unavailable.

    ``MPC_CASADI_PURE_PYTHON=1`` disables it; without a C compiler or when the build fails the
    condensing runs its NumPy code (the same products, equal to rounding).
    """
    return load_kernel(SOURCE, "nmpc_condense", ("mpc_casadi_condense",))


class CondenseKernel:
    """The condensing of one OCP structure in one C call on buffers bound once.

    Per call the linearisation is copied into the bound input buffers, the C function writes
    every output into one new array (so each step's QP owns its data), and views of it are
    returned. Not for concurrent use from threads (the controller using it is not either).
    """

    def __init__(self, lib: ctypes.CDLL, N: int, nz: int, nu: int, ny: int, nx: int,
                 cidx: np.ndarray, Qw: np.ndarray, Hu: np.ndarray, Wx: np.ndarray,
                 x_ref: np.ndarray, weigh_states: bool) -> None:
        self._fn = lib.mpc_casadi_condense
        nU = Hu.shape[0]
        self.N, self.nz, self.nu, self.ny, self.nx, self.nU = N, nz, nu, ny, nx, nU
        self.ncol = ncol = nU + nz + 1
        self._cidx = np.ascontiguousarray(cidx, dtype=np.intc)
        self._Qw = np.ascontiguousarray(Qw, dtype=np.float64).copy()
        self._Hu = np.ascontiguousarray(Hu, dtype=np.float64).copy()
        self._Wx = np.ascontiguousarray(Wx, dtype=np.float64).copy()
        self._xref = np.ascontiguousarray(x_ref, dtype=np.float64).copy()
        self.A = np.zeros((N, nz, nz))
        self.B = np.zeros((N, nz, nu))
        self.a = np.zeros((N, nz))
        self.C = np.zeros((N, ny, nz))
        self.y = np.zeros((N, ny))
        self.Z = np.zeros((N + 1, nz))
        self._W0 = np.zeros((nz, ncol))
        self._W0[:, nU : nU + nz] = np.eye(nz)
        sizes = (N * nz * ncol, N * ny * ncol, N * ny, nU * nU, nU, nU * nz, nU * ny)
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).tolist()
        self.size = int(self._offsets[-1])
        ws = Workspace(N=N, nz=nz, nu=nu, ny=ny, nx=nx, nU=nU, weigh=int(weigh_states))
        ws.cidx = self._cidx.ctypes.data_as(ctypes.POINTER(ctypes.c_int))
        for name, arr in (("Qw", self._Qw), ("Hu", self._Hu), ("Wx", self._Wx),
                          ("xref", self._xref), ("A", self.A), ("B", self.B), ("a", self.a),
                          ("C", self.C), ("y", self.y), ("Z", self.Z), ("W0", self._W0)):
            setattr(ws, name, arr.ctypes.data_as(_D))
        self.ws = ws
        self._ref = ctypes.c_void_p(ctypes.addressof(ws))
        self.m_in = 0
        self.U: np.ndarray | None = None

    def set_input_terms(self, index: tuple[np.ndarray, ...], h0: np.ndarray, Rbar: np.ndarray,
                        Wubar: np.ndarray, u_ref: np.ndarray) -> None:
        """Bind the gathered input rows (``MultipleShootingOCP._input_index``) and weights.

        :meth:`run` with ``U`` and ``u_prev`` then also returns the input terms.
        """
        c1, s1, c2, s2, gk, gs = index
        nU, nu = self.nU, self.nu
        self.m_in = m = int(h0.shape[0])
        ints = [np.ascontiguousarray(v, dtype=np.intc) for v in (c1, c2, gk)]
        dbls = [np.ascontiguousarray(v, dtype=np.float64).copy()
                for v in (s1, s2, gs, h0, Rbar, Wubar, u_ref)]
        self.U, self.u_prev, self._rd = np.zeros(nU), np.zeros(nu), np.zeros(nU)
        self._input_bound = (ints, dbls)  # alive while bound
        ws = self.ws
        ws.m_in = m
        for name, arr in zip(("c1", "c2", "gk"), ints, strict=True):
            setattr(ws, name, arr.ctypes.data_as(ctypes.POINTER(ctypes.c_int)))
        for name, arr in zip(("s1", "s2", "gs", "h0", "Rbar", "Wubar", "uref"), dbls,
                             strict=True):
            setattr(ws, name, arr.ctypes.data_as(_D))
        for name, arr in (("U", self.U), ("uprev", self.u_prev), ("rd", self._rd)):
            setattr(ws, name, arr.ctypes.data_as(_D))
        sizes = (self.size, m)
        self._size_in = int(sum(sizes))

    def run(self, A: np.ndarray, B: np.ndarray, a: np.ndarray, C: np.ndarray, y: np.ndarray,
            Z: np.ndarray, U: np.ndarray | None = None,
            u_prev: np.ndarray | None = None) -> tuple[np.ndarray, ...] | None:
        """``(W, CW, e0, H, qy, Qz, Qr)`` of a linearisation; None when an input is not finite.

        ``W`` is ``(N, nz, ncol)`` (nodes 1…N of ``[Γ | Ψ | c]``), ``CW`` ``(N, ny, ncol)``,
        ``e0`` ``(N, ny)``, ``H`` ``(nU, nU)`` (with ``H_u``, symmetric), ``qy`` ``(nU,)``
        (without the input terms), ``Qz`` ``(nU, nz)``, ``Qr`` ``(nU, ny)``. With the moves
        ``U`` and ``u_prev`` (after :meth:`set_input_terms`): ``qy`` includes the input cost's
        gradient and an eighth array, the input rows' right-hand sides, follows (the NumPy
        ``_input_terms``, operation for operation: equal).
        """
        inputs = U is not None and self.U is not None
        if inputs:
            np.copyto(self.U, U.reshape(-1))
            np.copyto(self.u_prev, u_prev)
        self.ws.inputs = int(inputs)
        np.copyto(self.A, A)
        np.copyto(self.B, B)
        np.copyto(self.a, a)
        np.copyto(self.C, C)
        np.copyto(self.y, y)
        np.copyto(self.Z, Z)
        out = np.empty(self._size_in if inputs else self.size)
        self.ws.out = ctypes.addressof(ctypes.c_char.from_buffer(out))  # cheaper than .ctypes
        if self._fn(self._ref):
            return None
        o = self._offsets
        N, nz, ny, nU, ncol = self.N, self.nz, self.ny, self.nU, self.ncol
        parts = (
            out[o[0] : o[1]].reshape(N, nz, ncol),
            out[o[1] : o[2]].reshape(N, ny, ncol),
            out[o[2] : o[3]].reshape(N, ny),
            out[o[3] : o[4]].reshape(nU, nU),
            out[o[4] : o[5]],
            out[o[5] : o[6]].reshape(nU, nz),
            out[o[6] : o[7]].reshape(nU, ny),
        )
        return (*parts, out[o[7] :]) if inputs else parts
