/* Benchmark peer (not part of the library): the generated controller step with its QP solved by
 * DAQP's C solver instead of Hildreth. Replaces the bundle's hildreth.c: DAQP is set up once on
 * the first solve (E and M fixed, q and h updated in place each step, DAQP's working set kept
 * as the warm start), and the answer goes through the same residual check as the Hildreth step
 * (QPProblem.residuals and QPBackend._verified). Needs DAQP's csrc (include and src). */
#include <math.h>
#include "mpcg_config.h"
#include "linalg.h"
#include "hildreth.h"
#include "api.h"
#include "utils.h"
#include "constants.h"

#define D (MPCG(data))
#define NQP MPCG_NQP
#define NM MPCG_NM

static DAQPWorkspace daqp_work;
static DAQPProblem daqp_qp;
static int daqp_ready = 0;
static int daqp_sense[NM > 0 ? NM : 1];
static c_float daqp_lower[NM > 0 ? NM : 1];
static c_float daqp_x[NQP];
static c_float daqp_lam[NM > 0 ? NM : 1];

static mpcg_real mpcg_abs(mpcg_real v)
{
    return v < MPCG_C(0.0) ? -v : v;
}

void MPCG(hildreth_reset_warm)(MPCG(workspace)* ws)
{
    int i;
    ws->has_warm = 0;
    if (daqp_ready) {
        for (i = 0; i < NM; ++i) {
            daqp_sense[i] = 0;
        }
        daqp_qp.sense = daqp_sense;
        daqp_update_ldp(DAQP_UPDATE_sense, &daqp_work, &daqp_qp);
    }
}

static int setup(MPCG(workspace)* ws)
{
    int i;
    c_float t = 0.0;
    for (i = 0; i < NM; ++i) {
        daqp_sense[i] = 0;
        daqp_lower[i] = -DAQP_INF;
    }
    daqp_qp.n = NQP;
    daqp_qp.m = NM;
    daqp_qp.ms = 0;
    daqp_qp.H = (c_float*)D.P;
    daqp_qp.f = ws->q;
    daqp_qp.A = (c_float*)D.G;
    daqp_qp.bupper = ws->h;
    daqp_qp.blower = daqp_lower;
    daqp_qp.sense = daqp_sense;
    daqp_qp.break_points = 0;
    daqp_qp.nh = 0;
    daqp_qp.problem_type = 0;
    allocate_daqp_settings(&daqp_work);
    if (setup_daqp(&daqp_qp, &daqp_work, &t) < 0) {
        return 0;
    }
    daqp_ready = 1;
    return 1;
}

/* the same check as hildreth.c's verified() */
static int verified(MPCG(workspace)* ws, int status)
{
    int i;
    mpcg_real primal = MPCG_C(0.0), dual = MPCG_C(0.0);
    mpcg_real h_scale = MPCG_C(0.0), q_scale = MPCG_C(0.0);
    if (!MPCG(all_finite)(NQP, ws->sol)) {
        ws->primal_residual = (mpcg_real)HUGE_VAL;
        ws->dual_residual = (mpcg_real)HUGE_VAL;
        return status == MPCG_ST_SOLVED ? MPCG_ST_SOLVED_INACCURATE : status;
    }
    MPCG(gemv)(NM, NQP, D.G, ws->sol, ws->tmp);
    for (i = 0; i < NM; ++i) {
        mpcg_real v = ws->tmp[i] - ws->h[i];
        if (v > primal) {
            primal = v;
        }
    }
    MPCG(gemv)(NQP, NQP, D.P, ws->sol, ws->tmp2);
    for (i = 0; i < NQP; ++i) {
        ws->tmp2[i] = ws->tmp2[i] + ws->q[i];
    }
    MPCG(gemv_t)(NM, NQP, D.G, ws->lam, ws->tmp);
    for (i = 0; i < NQP; ++i) {
        mpcg_real a = mpcg_abs(ws->tmp2[i] + ws->tmp[i]);
        if (a > dual || a != a) {
            dual = a;
        }
    }
    ws->primal_residual = primal;
    ws->dual_residual = dual;
    if (status != MPCG_ST_SOLVED) {
        return status;
    }
    for (i = 0; i < NM; ++i) {
        if (mpcg_abs(ws->h[i]) > h_scale) {
            h_scale = mpcg_abs(ws->h[i]);
        }
    }
    for (i = 0; i < NQP; ++i) {
        if (mpcg_abs(ws->q[i]) > q_scale) {
            q_scale = mpcg_abs(ws->q[i]);
        }
    }
    if (primal > D.eps_rel * (MPCG_C(1.0) + h_scale)
        || (MPCG_CHECK_DUAL && dual > D.eps_rel * (MPCG_C(1.0) + q_scale))) {
        return MPCG_ST_SOLVED_INACCURATE;
    }
    return status;
}

int MPCG(hildreth_solve)(MPCG(workspace)* ws)
{
    int i, status;
    DAQPResult res;
    if (!daqp_ready && !setup(ws)) {
        return MPCG_ST_NUMERICAL_ERROR;
    }
    daqp_update_ldp(DAQP_UPDATE_v | DAQP_UPDATE_d, &daqp_work, &daqp_qp);
    res.x = daqp_x;
    res.lam = daqp_lam;
    daqp_solve(&res, &daqp_work);
    ws->iterations = res.iter;
    if (res.exitflag > 0) {
        status = res.exitflag == 1 ? MPCG_ST_SOLVED : MPCG_ST_SOLVED_INACCURATE;
        for (i = 0; i < NQP; ++i) {
            ws->sol[i] = daqp_x[i];
        }
        for (i = 0; i < NM; ++i) {
            ws->lam[i] = daqp_lam[i];
        }
        ws->has_warm = 1;
    } else {
        status = res.exitflag == -1 ? MPCG_ST_PRIMAL_INFEASIBLE : MPCG_ST_NUMERICAL_ERROR;
        for (i = 0; i < NQP; ++i) {
            ws->sol[i] = (mpcg_real)NAN;
        }
        MPCG(hildreth_reset_warm)(ws);
    }
    return verified(ws, status);
}
