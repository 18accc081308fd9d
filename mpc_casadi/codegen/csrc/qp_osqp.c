/* QP glue of the "osqp" variant (fixed source): the condensed formulation's vectors
 * (q = Fq x - Rq r, h = gamma0 + Gamma u_prev; the QP the Hildreth variant solves) into OSQP's
 * generated embedded solver, then the same status mapping, warm start and verification
 * (qp_verify.c) as the Python OSQP backend. */
#include "mpcg_config.h"
#include "linalg.h"
#include "qp_verify.h"
#include "osqp.h"
#include MPCG_OSQP_WORKSPACE_HEADER

#define NZ MPCG_NZ
#define NM MPCG_NM
#define NCON MPCG_NCON
#define D (MPCG(data))

int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev);
void MPCG(qp_reset_warm)(MPCG(workspace)* ws);
void MPCG(qp_init)(MPCG(workspace)* ws);

static int has_iterate(int status)
{
    return status == MPCG_ST_SOLVED || status == MPCG_ST_SOLVED_INACCURATE
           || status == MPCG_ST_MAX_ITER;
}

/* QPProblem.residuals and QPBackend._verified (VerifySettings.failures) for x and the duals z
 * of the G rows (OSQPBackend: z = y of the rows l = -inf <= G x <= h). */
static int verified(MPCG(workspace)* ws, int status, const mpcg_real* x, const mpcg_real* z)
{
    MPCG(qp_residuals)(ws, NZ, NM, D.P, D.G, ws->qz, x, z, ws->tmp2, ws->tmp);
    if (status == MPCG_ST_SOLVED
        && !MPCG(qp_passes)(ws, NZ, NM, ws->qz, D.eps_abs, D.eps_rel, D.eps_gap_rel,
                            MPCG_CHECK_DUAL)) {
        status = MPCG_ST_SOLVED_INACCURATE;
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
    /* CondensedFormulation.vectors: q = Fq x - Rq r, h = gamma0 + Gamma u_prev */
    MPCG(gemv)(NZ, MPCG_NX, D.Fq, x_hat, ws->qz);
    MPCG(gemv)(NZ, MPCG_NY, D.Rq, r, ws->tmp2);
    for (j = 0; j < NZ; ++j) {
        ws->qz[j] = ws->qz[j] - ws->tmp2[j];
    }
    if (NM > 0) {
        MPCG(gemv)(NM, MPCG_NU, D.Gamma, u_prev, ws->tmp);
        for (i = 0; i < NM; ++i) {
            ws->h[i] = D.gamma0[i] + ws->tmp[i];
            ws->lo[i] = (mpcg_real)(-OSQP_INFTY);
            ws->up[i] = ws->h[i] < (mpcg_real)OSQP_INFTY ? ws->h[i] : (mpcg_real)OSQP_INFTY;
        }
    }
    ws->iterations = 0;
    if (osqp_update_data_vec(solver, ws->qz, NM > 0 ? ws->lo : OSQP_NULL,
                             NM > 0 ? ws->up : OSQP_NULL) != 0) {
        /* OSQP rejects l > u (a NaN bound): no solve, reported as a numerical error */
        for (j = 0; j < NZ; ++j) {
            ws->sol[j] = (mpcg_real)NAN;
        }
        MPCG(qp_residuals)(ws, NZ, NM, D.P, D.G, ws->qz, ws->sol, ws->sol, ws->tmp2, ws->tmp);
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
        for (j = 0; j < NZ; ++j) {
            ws->sol[j] = (mpcg_real)NAN;
        }
        MPCG(qp_residuals)(ws, NZ, NM, D.P, D.G, ws->qz, ws->sol, ws->sol, ws->tmp2, ws->tmp);
        ws->has_warm = 0;
        return status;
    }
    for (j = 0; j < NZ; ++j) {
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
