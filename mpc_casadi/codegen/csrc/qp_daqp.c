/* QP glue of the "daqp" variant (fixed source): the condensed formulation's vectors
 * (q = Fq x - Rq r, h = gamma0 + Gamma u_prev) into DAQP's dual active-set solver (vendored C,
 * daqp/), with the working set of the last solve as the warm start, then the same status
 * mapping and verification (qp_verify.c) as the Python DAQP backend (DaqpBackend).
 *
 * Static memory: DAQP's own setup (setup_daqp) allocates its workspace with malloc; here every
 * array is a static one sized at generation time (MPCG_NQP variables, MPCG_NM rows) and the
 * workspace is set up as allocate_daqp_workspace + allocate_daqp_ldp + setup_daqp_ldp do, once
 * in qp_init. The step calls only daqp_update_ldp and daqp_solve, which do not allocate for a
 * problem with inequality rows only (no equalities, soft, binary or hierarchical rows). */
#include "mpcg_config.h"
#include "linalg.h"
#include "qp_verify.h"
#include "api.h"
#include "utils.h"

#define NQP MPCG_NQP
#define NM MPCG_NM
#define NMA MPCG_NM_ALLOC
#define N1 (MPCG_NQP + 1)
#define DATA (MPCG(data))

int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev);
void MPCG(qp_reset_warm)(MPCG(workspace)* ws);
void MPCG(qp_init)(MPCG(workspace)* ws);

/* the workspace allocate_daqp_workspace(work, NQP, 0) and allocate_daqp_ldp(work, NQP, NM, 0,
 * 1, 1) would allocate */
static DAQPWorkspace dq_work;
static DAQPSettings dq_settings;
static DAQPProblem dq_qp;
static c_float dq_lam[N1], dq_lam_star[N1], dq_D[N1], dq_xldl[N1], dq_zldl[N1];
static c_float dq_L[N1 * (N1 + 1) / 2];
static int dq_WS[N1];
static c_float dq_u[NQP], dq_xold[NQP];
static int dq_prox_mask[NQP];
static c_float dq_scaling[NMA], dq_M[NQP * NMA], dq_Mu[NMA], dq_dupper[NMA], dq_dlower[NMA];
static int dq_sense[NMA];
static c_float dq_Rinv[(NQP + 1) * NQP / 2], dq_v[NQP];
/* the problem's vectors as DAQP reads them, and the result buffers */
static c_float dq_bupper[NMA], dq_blower[NMA];
static int dq_sense0[NMA]; /* all zero: the empty working set */
static c_float dq_x[NQP], dq_y[NMA];
static int dq_setup_flag = 0;

static int has_iterate(int status)
{
    return status == MPCG_ST_SOLVED || status == MPCG_ST_SOLVED_INACCURATE
           || status == MPCG_ST_MAX_ITER;
}

static void workspace_arrays(DAQPWorkspace* w)
{
    int i;
    w->n = NQP;
    w->Rinv = dq_Rinv;
    w->RinvD = 0;
    w->v = dq_v;
    w->scaling = dq_scaling;
    w->Mu = NM > 0 ? dq_Mu : 0;
    w->M = dq_M;
    w->dupper = dq_dupper;
    w->dlower = dq_dlower;
    w->sense = dq_sense;
    w->lam = dq_lam;
    w->lam_star = dq_lam_star;
    w->WS = dq_WS;
    w->D = dq_D;
    w->xldl = dq_xldl;
    w->zldl = dq_zldl;
    w->L = dq_L;
    for (i = 0; i < NQP; ++i) {
        dq_u[i] = 0.0; /* as calloc */
        dq_prox_mask[i] = 0;
    }
    w->u = dq_u;
    w->x = w->u;
    w->xold = dq_xold;
    w->prox_mask = dq_prox_mask;
    w->n_prox = 0;
    w->state = 0;
    w->soft_slack = 0;
    w->rho_ls = 0;
    w->rho_us = 0;
    w->w_ls = 0;
    w->w_us = 0;
    w->bnb = 0;
    w->outer_iter = 1;
    w->hierarchy = 0;
    w->avi = 0;
    w->eq = 0;
    w->timer = 0;
    reset_daqp_workspace(w);
}

/* DaqpBackend._setup: P and G fixed, bl = -DAQP_INF, sense 0, DaqpSettings.native() */
static int setup(MPCG(workspace)* ws)
{
    int i;
    daqp_default_settings(&dq_settings);
    dq_settings.primal_tol = DATA.daqp_primal_tol;
    dq_settings.dual_tol = DATA.daqp_dual_tol;
    dq_settings.iter_limit = MPCG_DAQP_ITER_LIMIT;
    dq_settings.eps_prox = DATA.daqp_eps_prox;
    dq_settings.time_limit = 0.0;
    dq_work.settings = &dq_settings;
    workspace_arrays(&dq_work);
    for (i = 0; i < NM; ++i) {
        dq_bupper[i] = ws->h[i] < DAQP_INF ? ws->h[i] : DAQP_INF;
        dq_blower[i] = -DAQP_INF;
        dq_sense0[i] = 0;
    }
    dq_qp.n = NQP;
    dq_qp.m = NM;
    dq_qp.ms = 0;
    dq_qp.H = (c_float*)DATA.P;
    dq_qp.f = ws->q;
    dq_qp.A = (c_float*)DATA.G;
    dq_qp.bupper = dq_bupper;
    dq_qp.blower = dq_blower;
    dq_qp.sense = dq_sense0;
    dq_qp.break_points = 0;
    dq_qp.nh = 0;
    dq_qp.problem_type = 0;
    /* setup_daqp_ldp: M, d, sense, Rinv and v formed */
    return daqp_update_ldp(DAQP_UPDATE_M | DAQP_UPDATE_d | DAQP_UPDATE_sense | DAQP_UPDATE_Rinv
                               | DAQP_UPDATE_v,
                           &dq_work, &dq_qp);
}

static void no_answer(MPCG(workspace)* ws)
{
    int j;
    for (j = 0; j < NQP; ++j) {
        ws->sol[j] = (mpcg_real)NAN;
    }
    MPCG(qp_residuals)(ws, NQP, NM, DATA.P, DATA.G, ws->q, ws->sol, ws->sol, ws->tmp2, ws->tmp);
    ws->has_warm = 0;
}

int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev)
{
    int i, j, flag, status;
    DAQPResult res;
    /* CondensedFormulation.vectors: q = Fq x - Rq r, h = gamma0 + Gamma u_prev */
    MPCG(gemv)(NQP, MPCG_NX, DATA.Fq, x_hat, ws->q);
    MPCG(gemv)(NQP, MPCG_NY, DATA.Rq, r, ws->tmp2);
    for (j = 0; j < NQP; ++j) {
        ws->q[j] = ws->q[j] - ws->tmp2[j];
    }
#if MPCG_NM > 0
    MPCG(gemv)(NM, MPCG_NU, DATA.Gamma, u_prev, ws->tmp);
    for (i = 0; i < NM; ++i) {
        ws->h[i] = DATA.gamma0[i] + ws->tmp[i];
        dq_bupper[i] = ws->h[i] < DAQP_INF ? ws->h[i] : DAQP_INF;
    }
#else
    (void)u_prev;
#endif
    ws->iterations = 0;
    if (dq_setup_flag < 0) { /* DaqpBackend: a failed setup answers every solve */
        no_answer(ws);
        return DATA.status_map[dq_setup_flag + MPCG_DAQP_FLAG_OFFSET];
    }
    /* DaqpBackend._update: model.update(f=q, bupper=min(h, DAQP_INF)) */
    flag = daqp_update_ldp(DAQP_UPDATE_v | (NM > 0 ? DAQP_UPDATE_d : 0), &dq_work, &dq_qp);
    if (flag < 0) {
        no_answer(ws);
        return MPCG_ST_NUMERICAL_ERROR;
    }
    if ((!MPCG_WARM_START || !ws->has_warm) && NM > 0) {
        /* start from the empty working set (model.update(sense=sense0)) */
        flag = daqp_update_ldp(DAQP_UPDATE_sense, &dq_work, &dq_qp);
        if (flag < 0) {
            no_answer(ws);
            return MPCG_ST_NUMERICAL_ERROR;
        }
    }
    res.x = dq_x;
    res.lam = dq_y;
    res.fval = 0.0;
    res.soft_slack = 0.0;
    res.exitflag = 0;
    res.iter = 0;
    res.nodes = 0;
    res.solve_time = 0.0;
    res.setup_time = 0.0;
    daqp_solve(&res, &dq_work);
    flag = res.exitflag;
    ws->iterations = res.iter;
    status = (flag >= -MPCG_DAQP_FLAG_OFFSET && flag < MPCG_STATUS_MAP_SIZE - MPCG_DAQP_FLAG_OFFSET)
                 ? DATA.status_map[flag + MPCG_DAQP_FLAG_OFFSET]
                 : MPCG_ST_UNKNOWN;
    if (flag <= 0) {
        no_answer(ws);
        return status;
    }
    for (j = 0; j < NQP; ++j) {
        ws->sol[j] = dq_x[j];
    }
    for (i = 0; i < NM; ++i) {
        ws->lam[i] = dq_y[i];
    }
    ws->has_warm = 1;
    /* QPProblem.residuals and QPBackend._verified (VerifySettings.failures) at x, z = lambda */
    MPCG(qp_residuals)(ws, NQP, NM, DATA.P, DATA.G, ws->q, ws->sol, ws->lam, ws->tmp2, ws->tmp);
    if (status == MPCG_ST_SOLVED
        && !MPCG(qp_passes)(ws, NQP, NM, ws->q, DATA.eps_abs, DATA.eps_rel, DATA.eps_gap_rel,
                            MPCG_CHECK_DUAL)) {
        status = MPCG_ST_SOLVED_INACCURATE;
    }
    if (!has_iterate(status)) {
        ws->has_warm = 0;
    }
    return status;
}

void MPCG(qp_reset_warm)(MPCG(workspace)* ws)
{
    ws->has_warm = 0;
}

void MPCG(qp_init)(MPCG(workspace)* ws)
{
    int i;
    for (i = 0; i < NMA; ++i) {
        ws->h[i] = MPCG_C(0.0);
        ws->lam[i] = MPCG_C(0.0);
    }
    for (i = 0; i < NQP; ++i) {
        ws->q[i] = MPCG_C(0.0);
    }
    ws->has_warm = 0;
    dq_setup_flag = setup(ws);
}
