/* QP glue of the "osqp" variant (fixed source): the sparse formulation's vectors
 * (q from r, b from x, h from u_prev) into OSQP's generated embedded solver, then the same
 * status mapping, warm start and residual verification as the Python OSQP backend. */
#include "mpcg_config.h"
#include "linalg.h"
#include "osqp.h"
#include MPCG_OSQP_WORKSPACE_HEADER

#define NX MPCG_NX
#define NY MPCG_NY
#define NDU MPCG_NDU
#define NM MPCG_NM
#define NZ MPCG_NZ
#define NEQ MPCG_NEQ
#define NCON MPCG_NCON
#define D (MPCG(data))

int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev);
void MPCG(qp_reset_warm)(MPCG(workspace)* ws);
void MPCG(qp_init)(MPCG(workspace)* ws);

static mpcg_real absr(mpcg_real v)
{
    return v < MPCG_C(0.0) ? -v : v;
}

static int has_iterate(int status)
{
    return status == MPCG_ST_SOLVED || status == MPCG_ST_SOLVED_INACCURATE
           || status == MPCG_ST_MAX_ITER;
}

/* y = S x for a CSC matrix with ncols columns (y has the row count, zeroed here). */
static void csc_mv(int nrows, int ncols, const int* cp, const int* ci, const mpcg_real* cx,
                   const mpcg_real* x, mpcg_real* y)
{
    int j, k;
    for (k = 0; k < nrows; ++k) {
        y[k] = MPCG_C(0.0);
    }
    for (j = 0; j < ncols; ++j) {
        for (k = cp[j]; k < cp[j + 1]; ++k) {
            y[ci[k]] += cx[k] * x[j];
        }
    }
}

/* QPProblem.residuals (primal, dual) and QPBackend._verified for x = sol_x, duals sol_y. */
static int verified(MPCG(workspace)* ws, int status, const mpcg_real* x, const mpcg_real* y)
{
    int i, j, k, ok;
    mpcg_real primal = MPCG_C(0.0), dual = MPCG_C(0.0), hs = MPCG_C(0.0), qs = MPCG_C(0.0);
    if (!MPCG(all_finite)(NZ, x)) {
        ws->primal_residual = (mpcg_real)HUGE_VAL;
        ws->dual_residual = (mpcg_real)HUGE_VAL;
    } else {
        mpcg_real worst_g = MPCG_C(0.0), worst_a = MPCG_C(0.0);
        int have_g = 0;
        /* G x - h over finite h (G acts on the Delta-U block only) */
        if (NM > 0) {
            MPCG(gemv)(NM, NDU, D.G, x, ws->tmp);
            for (i = 0; i < NM; ++i) {
                if (isfinite(ws->h[i])) {
                    mpcg_real v = ws->tmp[i] - ws->h[i];
                    if (!have_g || v > worst_g) {
                        worst_g = v;
                    }
                    have_g = 1;
                }
            }
        }
        /* |Aeq x - b| */
        csc_mv(NEQ, NZ, D.Aeq_p, D.Aeq_i, D.Aeq_x, x, ws->tmp);
        for (i = 0; i < NEQ; ++i) {
            mpcg_real v = absr(ws->tmp[i] - ws->lo[NM + i]);
            if (i == 0 || v > worst_a) {
                worst_a = v;
            }
        }
        if (have_g && isfinite(worst_g) && worst_g > primal) {
            primal = worst_g;
        }
        if (NEQ > 0 && isfinite(worst_a) && worst_a > primal) {
            primal = worst_a;
        }
        /* grad = P x + q + G^T z + Aeq^T y */
        csc_mv(NZ, NZ, D.P_p, D.P_i, D.P_x, x, ws->tmp);
        for (j = 0; j < NZ; ++j) {
            ws->tmp[j] = ws->tmp[j] + ws->qz[j];
        }
        for (j = 0; j < NDU && NM > 0; ++j) {
            mpcg_real s = MPCG_C(0.0);
            for (i = 0; i < NM; ++i) {
                s += D.G[(long)i * NDU + j] * y[i];
            }
            ws->tmp[j] = ws->tmp[j] + s;
        }
        for (j = 0; j < NZ; ++j) {
            mpcg_real s = MPCG_C(0.0);
            for (k = D.Aeq_p[j]; k < D.Aeq_p[j + 1]; ++k) {
                s += D.Aeq_x[k] * y[NM + D.Aeq_i[k]];
            }
            ws->tmp[j] = ws->tmp[j] + s;
        }
        for (j = 0; j < NZ; ++j) {
            mpcg_real a = absr(ws->tmp[j]);
            if (j == 0 || a > dual || a != a) {
                dual = a;
            }
        }
        ws->primal_residual = primal;
        ws->dual_residual = dual;
    }
    if (status == MPCG_ST_SOLVED) {
        for (i = 0; i < NM; ++i) {
            if (isfinite(ws->h[i]) && absr(ws->h[i]) > hs) {
                hs = absr(ws->h[i]);
            }
        }
        for (i = 0; i < NEQ; ++i) {
            if (isfinite(ws->lo[NM + i]) && absr(ws->lo[NM + i]) > hs) {
                hs = absr(ws->lo[NM + i]);
            }
        }
        for (j = 0; j < NZ; ++j) {
            mpcg_real a = absr(ws->qz[j]);
            if (j == 0 || a > qs || a != a) {
                qs = a;
            }
        }
        ok = ws->primal_residual <= D.primal_tol * (MPCG_C(1.0) + hs);
        if (MPCG_CHECK_DUAL) {
            ok = ok && ws->dual_residual <= D.dual_tol * (MPCG_C(1.0) + qs);
        }
        if (!ok) {
            status = MPCG_ST_SOLVED_INACCURATE;
        }
    }
    if (!has_iterate(status)) {
        ws->has_warm = 0;
    }
    return status;
}

int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev)
{
    int i, j, status, native;
    OSQPSolver* solver = &MPCG_OSQP_SOLVER;
    const mpcg_real* x;
    const mpcg_real* y;
    /* SparseFormulation.vectors: q = qy_stack r, b = Bx0 x, h = gamma0 + Gamma u_prev */
    for (j = 0; j < NDU; ++j) {
        ws->qz[j] = MPCG_C(0.0);
    }
    MPCG(gemv)(NX, NY, D.negCtQ, r, ws->tmp_x);
    for (i = 0; i < MPCG_NP; ++i) {
        for (j = 0; j < NX; ++j) {
            ws->qz[NDU + i * NX + j] = ws->tmp_x[j];
        }
    }
    if (NM > 0) {
        MPCG(gemv)(NM, MPCG_NU, D.Gamma, u_prev, ws->tmp);
        for (i = 0; i < NM; ++i) {
            ws->h[i] = D.gamma0[i] + ws->tmp[i];
            ws->lo[i] = (mpcg_real)(-OSQP_INFTY);
            ws->up[i] = ws->h[i] < (mpcg_real)OSQP_INFTY ? ws->h[i] : (mpcg_real)OSQP_INFTY;
        }
    }
    MPCG(gemv)(NX, NX, D.Ab, x_hat, ws->tmp_x);
    for (i = 0; i < NEQ; ++i) {
        mpcg_real b = i < NX ? ws->tmp_x[i] : MPCG_C(0.0);
        ws->lo[NM + i] = b;
        ws->up[NM + i] = b;
    }
    ws->iterations = 0;
    if (osqp_update_data_vec(solver, ws->qz, ws->lo, ws->up) != 0) {
        /* OSQP rejects l > u (a NaN state): no solve, reported as a numerical error */
        for (j = 0; j < NDU; ++j) {
            ws->sol[j] = (mpcg_real)NAN;
        }
        ws->primal_residual = (mpcg_real)HUGE_VAL;
        ws->dual_residual = (mpcg_real)HUGE_VAL;
        ws->has_warm = 0;
        return MPCG_ST_NUMERICAL_ERROR;
    }
    if (MPCG_WARM_START && ws->has_warm) {
        osqp_warm_start(solver, ws->warm_x, ws->warm_y);
    } else {
        for (j = 0; j < MPCG_NTMP; ++j) {
            ws->tmp[j] = MPCG_C(0.0);
        }
        osqp_warm_start(solver, ws->tmp, ws->tmp);
    }
    osqp_solve(solver);
    native = (int)solver->info->status_val;
    status = (native >= 0 && native < MPCG_STATUS_MAP_SIZE) ? D.status_map[native]
                                                             : MPCG_ST_UNKNOWN;
    ws->iterations = (int)solver->info->iter;
    x = solver->solution->x;
    y = solver->solution->y;
    if (has_iterate(status) && MPCG(all_finite)(NZ, x)) {
        for (j = 0; j < NZ; ++j) {
            ws->warm_x[j] = x[j];
        }
        for (i = 0; i < NCON; ++i) {
            ws->warm_y[i] = y[i];
        }
        ws->has_warm = 1;
    }
    if (!has_iterate(status)) {
        for (j = 0; j < NDU; ++j) {
            ws->sol[j] = (mpcg_real)NAN;
        }
        ws->primal_residual = (mpcg_real)HUGE_VAL;
        ws->dual_residual = (mpcg_real)HUGE_VAL;
        ws->has_warm = 0;
        return status;
    }
    for (j = 0; j < NDU; ++j) {
        ws->sol[j] = x[j];
    }
    return verified(ws, status, x, y);
}

void MPCG(qp_reset_warm)(MPCG(workspace)* ws)
{
    ws->has_warm = 0;
}

void MPCG(qp_init)(MPCG(workspace)* ws)
{
    int i;
    for (i = 0; i < MPCG_NCON_ALLOC; ++i) {
        ws->lo[i] = MPCG_C(0.0);
        ws->up[i] = MPCG_C(0.0);
        ws->warm_y[i] = MPCG_C(0.0);
    }
    for (i = 0; i < NZ; ++i) {
        ws->warm_x[i] = MPCG_C(0.0);
        ws->qz[i] = MPCG_C(0.0);
    }
}
