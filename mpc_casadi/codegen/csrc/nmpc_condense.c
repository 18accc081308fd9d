/* The condensed QP of the NMPC step in fixed C (static memory): the CasADi stage function
 * nmpc_cond_stage gives each interval's linearisation (defect a_i = f(z_i, u_j) - z_{i+1},
 * Jacobians A_i, B_i on their structural nonzeros, the output y and its Jacobian C at z_{i+1});
 * a forward pass builds W_{i+1} = A_i W_i + E_i (W_i = [Gam_i | Psi_i | c_i], only the columns
 * of the moves applied so far), a backward pass accumulates the weighted sensitivities
 *   V_k = X_k + A_k^T V_{k+1},  X_k = C_k^T Q_k [C_k W_k | e_k | -I] + Wx-terms,
 * and interval i adds B_i^T V_{i+1} to the rows of its move cidx_i: the Hessian's lower block
 * triangle, Qz, q0 and Qr in O(N^2) (no product of the full prediction matrices). The result is
 * the packed column of mpc_casadi.nmpc.condensing.condensed_qp_function (same layout), with the
 * same signature as a CasADi-generated function, so the step calls it as it calls CasADi's. */
#include <string.h>

#include "nmpc_condense_data.h"
#include "nmpc_funcs.h"

typedef nmpc_cs_real cs_real;

#define CS_N NMPC_CS_N
#define CS_NZ NMPC_CS_NZ
#define CS_NU NMPC_CS_NU
#define CS_NY NMPC_CS_NY
#define CS_NX NMPC_CS_NX
#define CS_NQP NMPC_CS_NQP
#define CS_NM NMPC_CS_NM
#define CS_NCOL (CS_NQP + CS_NZ + 1)  /* W: [Gam | Psi | c] */
#define CS_NE (CS_NZ + 1 + CS_NY)     /* the columns after Gam in V: [Psi | gradient | Qr] */
#define CS_NV (CS_NQP + CS_NE)

/* the stage function's work arrays */
static const cs_real* cs_arg[NMPC_CS_SZ_ARG + 1];
static cs_real* cs_res[NMPC_CS_SZ_RES + 1];
static int cs_iw[NMPC_CS_SZ_IW + 1];
static cs_real cs_w[NMPC_CS_SZ_W + 1];

/* every interval's linearisation (the nonzeros of the stage function's outputs) */
static cs_real cs_a[CS_N * CS_NZ], cs_y[CS_N * CS_NY];
static cs_real cs_A[CS_N * (NMPC_CS_NNZ_A + 1)], cs_B[CS_N * (NMPC_CS_NNZ_B + 1)];
static cs_real cs_C[CS_N * (NMPC_CS_NNZ_C + 1)];
/* row-major blocks: two W (forward), two V (backward), T = Q [C W | e | -I], the rows of
 * [Qz | q0 | Qr] */
static cs_real cs_W0[CS_NZ * CS_NCOL], cs_W1[CS_NZ * CS_NCOL];
static cs_real cs_V0[CS_NZ * CS_NV], cs_V1[CS_NZ * CS_NV], cs_T[CS_NY * CS_NV];
static cs_real cs_E[CS_NQP * CS_NE];

/* the move columns node k (1..N) depends on: (cidx_{k-1} + 1) nu (cidx non-decreasing) */
static int cs_active(int k)
{
    return (nmpc_cs_cidx[k - 1] + 1) * CS_NU;
}

/* y[0:n] += a x[0:n] */
static void cs_axpy(cs_real a, const cs_real* restrict x, cs_real* restrict y, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        y[i] += a * x[i];
    }
}

/* y (nrows of ld) += M x on the columns [0, na) and [NQP, ncol), M given in CSC on (colind,
 * row, v): y[row_p] += v_p x[k] for the entries of column k; transposed: y[k] += v_p x[row_p] */
static void cs_spmm(const cs_real* v, const int* colind, const int* row, int ncols_of_m,
                    const cs_real* x, cs_real* y, int ld, int na, int ncol, int transpose)
{
    int k, p;
    for (k = 0; k < ncols_of_m; ++k) {
        for (p = colind[k]; p < colind[k + 1]; ++p) {
            const int src = transpose ? row[p] : k, dst = transpose ? k : row[p];
            cs_axpy(v[p], x + src * ld, y + dst * ld, na);
            cs_axpy(v[p], x + src * ld + CS_NQP, y + dst * ld + CS_NQP, ncol - CS_NQP);
        }
    }
}

/* y += M x for a constant CSR matrix (rowptr, col, val) */
static void cs_csr(const int* rp, const int* ci, const cs_real* val, int rows, const cs_real* x,
                   cs_real* y, cs_real sign)
{
    int i, p;
    for (i = 0; i < rows; ++i) {
        cs_real s = (cs_real)0;
        for (p = rp[i]; p < rp[i + 1]; ++p) {
            s += val[p] * x[ci[p]];
        }
        y[i] += sign * s;
    }
}

int nmpc_condensed_qp(const cs_real** arg, cs_real** res, int* iw, cs_real* w, int mem)
{
    const cs_real* Z = arg[0];
    const cs_real* U = arg[1];
    const cs_real* up = arg[2];
    cs_real* out = res[0];
    cs_real* H = out + NMPC_CS_OFF_H;
    cs_real* W = out + NMPC_CS_OFF_W;
    cs_real *Wp = cs_W0, *Wn = cs_W1, *V = cs_V0, *Vn = cs_V1, *t;
    int i, k, c, r, q, p, na;
    (void)iw;
    (void)w;
    (void)mem;
    memset(out, 0, sizeof(cs_real) * NMPC_CS_OFF_W); /* H, q0, Qz, Qr; W and h are written */
    memset(cs_E, 0, sizeof(cs_E));
    /* -- forward: every interval's linearisation, W_{i+1} = A_i W_i + E_i ------------------- */
    for (i = 0; i < CS_N; ++i) {
        const int j = nmpc_cs_cidx[i];
        const cs_real* Av = cs_A + i * (NMPC_CS_NNZ_A + 1);
        const cs_real* Bv = cs_B + i * (NMPC_CS_NNZ_B + 1);
        cs_real* Wi = W + i * CS_NCOL * CS_NZ; /* packed, column-major */
        cs_arg[0] = Z + i * CS_NZ;
        cs_arg[1] = Z + (i + 1) * CS_NZ;
        cs_arg[2] = U + j * CS_NU;
        cs_res[0] = cs_a + i * CS_NZ;
        cs_res[1] = cs_A + i * (NMPC_CS_NNZ_A + 1);
        cs_res[2] = cs_B + i * (NMPC_CS_NNZ_B + 1);
        cs_res[3] = cs_y + i * CS_NY;
        cs_res[4] = cs_C + i * (NMPC_CS_NNZ_C + 1);
        nmpc_cond_stage(cs_arg, cs_res, cs_iw, cs_w, 0);
        memset(Wn, 0, sizeof(cs_W0));
        if (i == 0) { /* W_0 = [0 | I | 0]: A_0 W_0 = [0 | A_0 | 0] */
            for (k = 0; k < CS_NZ; ++k) {
                for (p = nmpc_cs_A_colind[k]; p < nmpc_cs_A_colind[k + 1]; ++p) {
                    Wn[nmpc_cs_A_row[p] * CS_NCOL + CS_NQP + k] = Av[p];
                }
            }
        } else {
            cs_spmm(Av, nmpc_cs_A_colind, nmpc_cs_A_row, CS_NZ, Wp, Wn, CS_NCOL, cs_active(i),
                    CS_NCOL, 0);
        }
        for (k = 0; k < CS_NU; ++k) { /* + B_i in the columns of move j */
            for (p = nmpc_cs_B_colind[k]; p < nmpc_cs_B_colind[k + 1]; ++p) {
                Wn[nmpc_cs_B_row[p] * CS_NCOL + j * CS_NU + k] += Bv[p];
            }
        }
        na = cs_active(i + 1);
        for (r = 0; r < CS_NZ; ++r) {
            cs_real* row = Wn + r * CS_NCOL;
            row[CS_NCOL - 1] += cs_a[i * CS_NZ + r];
            for (c = 0; c < na; ++c) {
                Wi[c * CS_NZ + r] = row[c];
            }
            for (c = CS_NQP; c < CS_NCOL; ++c) {
                Wi[c * CS_NZ + r] = row[c];
            }
        }
        memset(Wi + na * CS_NZ, 0, sizeof(cs_real) * (CS_NQP - na) * CS_NZ); /* later moves */
        t = Wp;
        Wp = Wn;
        Wn = t;
    }
    /* -- backward: V_k = X_k + A_k^T V_{k+1}; interval k-1 adds B_{k-1}^T V_k --------------- */
    for (k = CS_N; k >= 1; --k) {
        const cs_real* Wk = W + (k - 1) * CS_NCOL * CS_NZ; /* W of node k, column-major */
        const cs_real* Cv = cs_C + (k - 1) * (NMPC_CS_NNZ_C + 1);
        const cs_real* Bv = cs_B + (k - 1) * (NMPC_CS_NNZ_B + 1);
        const cs_real* qw = nmpc_cs_Qw + (k - 1) * CS_NY;
        const int j = nmpc_cs_cidx[k - 1];
        na = cs_active(k);
        memset(Vn, 0, sizeof(cs_V0));
        if (k < CS_N) { /* A_k^T V_{k+1} on the columns node k needs */
            cs_spmm(cs_A + k * (NMPC_CS_NNZ_A + 1), nmpc_cs_A_colind, nmpc_cs_A_row, CS_NZ, V,
                    Vn, CS_NV, na, CS_NV, 1);
        }
        t = V;
        V = Vn;
        Vn = t;
        /* T = Q [C W_k | e_k | -I] (ny rows), then V += C^T T */
        memset(cs_T, 0, sizeof(cs_T));
        for (r = 0; r < CS_NZ; ++r) {
            for (p = nmpc_cs_C_colind[r]; p < nmpc_cs_C_colind[r + 1]; ++p) {
                cs_real* tq = cs_T + nmpc_cs_C_row[p] * CS_NV;
                const cs_real cv = Cv[p];
                for (c = 0; c < na; ++c) {
                    tq[c] += cv * Wk[c * CS_NZ + r];
                }
                for (c = CS_NQP; c < CS_NCOL; ++c) {
                    tq[c] += cv * Wk[c * CS_NZ + r];
                }
            }
        }
        for (q = 0; q < CS_NY; ++q) {
            cs_real* tq = cs_T + q * CS_NV;
            tq[CS_NCOL - 1] = cs_y[(k - 1) * CS_NY + q] + tq[CS_NCOL - 1]; /* e = y + C c */
            tq[CS_NCOL + q] = (cs_real)-1;
            for (c = 0; c < na; ++c) {
                tq[c] *= qw[q];
            }
            for (c = CS_NQP; c < CS_NV; ++c) {
                tq[c] *= qw[q];
            }
        }
        for (r = 0; r < CS_NZ; ++r) {
            for (p = nmpc_cs_C_colind[r]; p < nmpc_cs_C_colind[r + 1]; ++p) {
                const cs_real* tq = cs_T + nmpc_cs_C_row[p] * CS_NV;
                cs_axpy(Cv[p], tq, V + r * CS_NV, na);
                cs_axpy(Cv[p], tq + CS_NQP, V + r * CS_NV + CS_NQP, CS_NE);
            }
        }
#if NMPC_CS_WEIGH
        for (r = 0; r < CS_NX; ++r) { /* Wx [Gam_x | Psi_x | x_k + c_k - x_ref] */
            const cs_real wx = (cs_real)nmpc_cs_Wx[r];
            cs_real* vr = V + r * CS_NV;
            for (c = 0; c < na; ++c) {
                vr[c] += wx * Wk[c * CS_NZ + r];
            }
            for (c = CS_NQP; c < CS_NCOL - 1; ++c) {
                vr[c] += wx * Wk[c * CS_NZ + r];
            }
            vr[CS_NCOL - 1] += wx * ((Z[k * CS_NZ + r] + Wk[(CS_NCOL - 1) * CS_NZ + r])
                                     - (cs_real)nmpc_cs_xref[r]);
        }
#endif
        /* interval k-1 (move j): rows j nu.. of H (columns < na, stored row-major) and of
         * [Qz | q0 | Qr] += B^T V */
        for (r = 0; r < CS_NU; ++r) {
            const int row = j * CS_NU + r;
            for (p = nmpc_cs_B_colind[r]; p < nmpc_cs_B_colind[r + 1]; ++p) {
                const cs_real* vs = V + nmpc_cs_B_row[p] * CS_NV;
                cs_axpy(Bv[p], vs, H + row * CS_NQP, na);
                cs_axpy(Bv[p], vs + CS_NQP, cs_E + row * CS_NE, CS_NE);
            }
        }
    }
    /* H: entry (row, col) with block(col) <= block(row) is at H[row * NQP + col]; mirrored (the
     * diagonal blocks averaged), + Hu */
    for (r = 0; r < CS_NQP; ++r) {
        for (c = 0; c <= r; ++c) {
            const int same = r / CS_NU == c / CS_NU;
            const cs_real v = same ? (cs_real)0.5 * (H[c * CS_NQP + r] + H[r * CS_NQP + c])
                                   : H[r * CS_NQP + c];
            H[c * CS_NQP + r] = v;
            H[r * CS_NQP + c] = v;
        }
    }
    for (p = 0; p < NMPC_CS_NNZ_HU; ++p) {
        H[nmpc_cs_Hu_ci[p] * CS_NQP + nmpc_cs_Hu_ri[p]] += (cs_real)nmpc_cs_Hu_v[p];
    }
    {
        cs_real* q0 = out + NMPC_CS_OFF_Q0;
        cs_real* Qz = out + NMPC_CS_OFF_QZ;
        cs_real* Qr = out + NMPC_CS_OFF_QR;
        cs_real* h = out + NMPC_CS_OFF_H0;
        for (i = 0; i < CS_NQP; ++i) {
            const cs_real* e = cs_E + i * CS_NE;
            for (c = 0; c < CS_NZ; ++c) {
                Qz[c * CS_NQP + i] = e[c];
            }
            q0[i] = e[CS_NZ] + (cs_real)nmpc_cs_k0[i];
            for (q = 0; q < CS_NY; ++q) {
                Qr[q * CS_NQP + i] = e[CS_NZ + 1 + q];
            }
        }
        /* the input terms: gu = Ku u + Kp u_prev + k0; h = h0 + Gam u_prev - G u */
        cs_csr(nmpc_cs_Ku_rp, nmpc_cs_Ku_ci, nmpc_cs_Ku_v, CS_NQP, U, q0, (cs_real)1);
        cs_csr(nmpc_cs_Kp_rp, nmpc_cs_Kp_ci, nmpc_cs_Kp_v, CS_NQP, up, q0, (cs_real)1);
        for (i = 0; i < CS_NM; ++i) {
            h[i] = (cs_real)nmpc_cs_h0[i];
        }
        cs_csr(nmpc_cs_Gp_rp, nmpc_cs_Gp_ci, nmpc_cs_Gp_v, CS_NM, up, h, (cs_real)1);
        cs_csr(nmpc_cs_G_rp, nmpc_cs_G_ci, nmpc_cs_G_v, CS_NM, U, h, (cs_real)-1);
    }
    return 0;
}
