/* The NMPC real-time-iteration step (fixed source), the order of NMPCController.make_step:
 * preparation (EKF time update with the last input, shift of the guess, re-seed when needed,
 * the condensed QP of the CasADi function nmpc_condensed_qp), the EKF measurement update, one
 * DAQP solve on static workspaces (the data qpsolvers hands to DAQP: H, f, A = G, bupper = h,
 * blower = -1e30), the acceptance rule (an answer, finite x, primal residual <= max_primal *
 * (1 + ||h||_inf)), the fallback ladder (plan, shifted plan, hold) and the clamp to the rate and
 * amplitude limits (in double); before the measurement update, the innovation gate with
 * re-acquisition (InnovationGate.check). Static memory only; the real type nmpc_real
 * (nmpc_config.h: double, or float with CasADi's functions in float and DAQP built with
 * DAQP_SINGLE_PRECISION). */
#include <math.h>
#include <string.h>

#include "nmpc_config.h"
#include "nmpc_funcs.h"
#include "nmpc_step.h"
#include "api.h"
#include "daqp.h"
#include "utils.h"

#if NMPC_FLOAT
#ifndef DAQP_SINGLE_PRECISION
#error "a float NMPC step needs DAQP compiled with -DDAQP_SINGLE_PRECISION"
#endif
#define R_FABS fabsf
#else
#ifdef DAQP_SINGLE_PRECISION
#error "a double NMPC step needs DAQP in double precision"
#endif
#define R_FABS fabs
#endif
#define R(x) ((nmpc_real)(x))

#define N NMPC_N
#define NC NMPC_NC
#define NZ NMPC_NZ
#define NU NMPC_NU
#define NY NMPC_NY
#define NQP NMPC_NQP
#define NM NMPC_NM
#define N1 (NQP + 1)
#define NCOL (NQP + NZ + 1)

/* CasADi work arrays (the largest of the generated functions) */
static const nmpc_real* c_arg[NMPC_SZ_ARG + 1];
static nmpc_real* c_res[NMPC_SZ_RES + 1];
static int c_iw[NMPC_SZ_IW + 1];
static nmpc_real c_w[NMPC_SZ_W + 1];

/* controller state */
static nmpc_real s_z[NZ], s_P[NZ * NZ];
#if NMPC_EKF
static nmpc_real s_prior_z[NZ], s_prior_P[NZ * NZ]; /* the estimate before the last update */
#endif
static int s_has_prior, s_bad, s_has_pending, s_reseed, s_plan_len, s_reseeds;
static nmpc_real s_pending[NU], s_u[NU];
static nmpc_real s_Z[(N + 1) * NZ], s_U[NC * NU], s_plan[NC * NU];
static nmpc_real s_packed[NMPC_NPACKED];
#if NMPC_GATE
static int s_gated_n;                     /* InnovationGate._gated: count and last sample */
static nmpc_real s_gated[NMPC_NMEAS];
#endif
#if NMPC_INIT_SAMPLES > 1
static int s_cand_n;                      /* InnovationGate._candidates: count, last sample */
static nmpc_real s_cand[NMPC_NMEAS];
#endif
static int s_initialized; /* NMPCController._initialized */

/* DAQP on static arrays (allocate_daqp_workspace + allocate_daqp_ldp would malloc these) */
static DAQPWorkspace dq_work;
static DAQPSettings dq_settings;
static DAQPProblem dq_qp;
static c_float dq_lam[N1], dq_lam_star[N1], dq_D[N1], dq_xldl[N1], dq_zldl[N1];
static c_float dq_L[N1 * (N1 + 1) / 2];
static int dq_WS[N1];
static c_float dq_u[NQP], dq_xold[NQP];
static int dq_prox_mask[NQP];
static c_float dq_scaling[NM], dq_M[NQP * NM], dq_Mu[NM], dq_dupper[NM], dq_dlower[NM];
static int dq_sense[NM], dq_sense0[NM];
static c_float dq_Rinv[(NQP + 1) * NQP / 2], dq_v[NQP];
static c_float dq_H[NQP * NQP], dq_f[NQP], dq_A[NM * NQP], dq_bupper[NM], dq_blower[NM];
static c_float dq_x[NQP], dq_y[NM];

static int finite(const nmpc_real* v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}

static void daqp_arrays(void)
{
    DAQPWorkspace* w = &dq_work;
    memset(w, 0, sizeof(*w));
    daqp_default_settings(&dq_settings); /* the defaults daqp.solve uses */
#if NMPC_DAQP_SET /* DaqpSettings.native() of the native backend */
    dq_settings.primal_tol = NMPC_DAQP_PRIMAL_TOL;
    dq_settings.dual_tol = NMPC_DAQP_DUAL_TOL;
    dq_settings.iter_limit = NMPC_DAQP_ITER_LIMIT;
    dq_settings.eps_prox = NMPC_DAQP_EPS_PROX;
    dq_settings.time_limit = NMPC_DAQP_TIME_LIMIT;
#endif
    w->settings = &dq_settings;
    w->n = NQP;
    w->Rinv = dq_Rinv;
    w->RinvD = 0;
    w->v = dq_v;
    w->scaling = dq_scaling;
    w->Mu = dq_Mu;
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
    memset(dq_u, 0, sizeof(dq_u));
    memset(dq_prox_mask, 0, sizeof(dq_prox_mask));
    w->u = dq_u;
    w->x = w->u;
    w->xold = dq_xold;
    w->prox_mask = dq_prox_mask;
    w->n_prox = 0;
    w->outer_iter = 1;
    reset_daqp_workspace(w);
}

/* hook (branch ccondense): NMPC_DAQP_WARM 1 starts DAQP from the last accepted solve's working
 * set shifted by one move (nmpc_ws_src: the row each row takes its state from, -1: none) */
#ifndef NMPC_DAQP_WARM
#define NMPC_DAQP_WARM 0
#endif
#if NMPC_DAQP_WARM
static int s_ws_prev[NM], s_ws_valid;
#endif

/* one new QP (H changes every step): set up as setup_daqp does, solve from the empty set */
static int qp_solve(int* iterations)
{
    int i, flag;
    DAQPResult res;
    daqp_arrays();
    for (i = 0; i < NM; ++i) {
        dq_blower[i] = -DAQP_INF;
        dq_sense0[i] = 0;
#if NMPC_DAQP_WARM
        if (s_ws_valid && nmpc_ws_src[i] >= 0 && s_ws_prev[nmpc_ws_src[i]]) {
            dq_sense0[i] = DAQP_ACTIVE;
        }
#endif
    }
    dq_qp.n = NQP;
    dq_qp.m = NM;
    dq_qp.ms = 0;
    dq_qp.H = dq_H;
    dq_qp.f = dq_f;
    dq_qp.A = dq_A;
    dq_qp.bupper = dq_bupper;
    dq_qp.blower = dq_blower;
    dq_qp.sense = dq_sense0;
    dq_qp.break_points = 0;
    dq_qp.nh = 0;
    dq_qp.problem_type = 0;
    flag = daqp_update_ldp(DAQP_UPDATE_M | DAQP_UPDATE_d | DAQP_UPDATE_sense | DAQP_UPDATE_Rinv
                               | DAQP_UPDATE_v,
                           &dq_work, &dq_qp);
    *iterations = 0;
    if (flag < 0) {
        return flag;
    }
    memset(&res, 0, sizeof(res));
    res.x = dq_x;
    res.lam = dq_y;
    daqp_solve(&res, &dq_work);
    *iterations = res.iter;
#if NMPC_DAQP_WARM
    memset(s_ws_prev, 0, sizeof(s_ws_prev));
    s_ws_valid = res.exitflag == 1 || res.exitflag == 2;
    for (i = 0; s_ws_valid && i < dq_work.n_active; ++i) {
        s_ws_prev[dq_work.WS[i]] = 1;
    }
#endif
    return res.exitflag;
}

static void call(int (*f)(const nmpc_real**, nmpc_real**, int*, nmpc_real*, int))
{
    f(c_arg, c_res, c_iw, c_w, 0);
}

#if NMPC_EKF
/* DisturbanceEKF._adopt: finite and (with a range) h(z) inside [y_lo, y_hi] with finite C */
static int adopt(const nmpc_real* z, const nmpc_real* P, const nmpc_real* yh,
                 const nmpc_real* Cv)
{
    int i;
    if (!finite(z, NZ) || !finite(P, NZ * NZ)) {
        return 0;
    }
#if NMPC_YRANGE
    for (i = 0; i < NY; ++i) {
        if (!(yh[i] >= nmpc_y_lo[i] && yh[i] <= nmpc_y_hi[i])) {
            return 0;
        }
    }
    if (!finite(Cv, NY * NZ)) {
        return 0;
    }
#else
    (void)yh;
    (void)Cv;
    (void)i;
#endif
    memcpy(s_z, z, sizeof(s_z));
    memcpy(s_P, P, sizeof(s_P));
    return 1;
}

#if NMPC_EKF_HOLD
/* DisturbanceEKF._model_defined: the model's right-hand side, the output and its Jacobian are
 * finite at the estimate under the input u (nmpc_model_defined) */
static int model_defined(const nmpc_real* u)
{
    static nmpc_real v[NMPC_NDEFINED];
    if (!finite(s_z, NZ) || !finite(u, NU)) {
        return 0;
    }
    c_arg[0] = s_z;
    c_arg[1] = u;
    c_res[0] = v;
    call(nmpc_model_defined);
    return finite(v, NMPC_NDEFINED);
}
#endif

/* DisturbanceEKF.predict's rule for a prediction it does not adopt: the estimate held over the
 * period with P + Q when only the integrator left the model's domain (the model is defined at
 * the estimate), else back to the estimate before the last measurement update */
static void predict_rejected(void)
{
    int i;
    s_bad = 1;
#if NMPC_EKF_HOLD
    if (model_defined(s_pending)) {
        for (i = 0; i < NZ * NZ; ++i) {
            s_P[i] += nmpc_Q[i];
        }
        return;
    }
#endif
    (void)i;
    if (s_has_prior) {
        memcpy(s_z, s_prior_z, sizeof(s_z));
        memcpy(s_P, s_prior_P, sizeof(s_P));
    }
}
#endif

static void predict(void)
{
    static nmpc_real zf[NZ], Pf[NZ * NZ], yf[NY], Cf[NY * NZ];
    c_arg[0] = s_z;
    c_arg[1] = s_P;
    c_arg[2] = s_pending;
    c_res[0] = zf;
    c_res[1] = Pf;
    c_res[2] = yf;
    c_res[3] = Cf;
    call(nmpc_ekf_predict);
#if NMPC_EKF
    if (!adopt(zf, Pf, yf, Cf)) {
        predict_rejected();
    }
    s_has_prior = 0;
#else
    memcpy(s_z, zf, sizeof(s_z));
#endif
}

static void correct(const nmpc_real* y)
{
    static nmpc_real zc[NZ], Pc[NZ * NZ], yc[NY], Cc[NY * NZ];
#if NMPC_EKF
    nmpc_real pz[NZ], pP[NZ * NZ];
    if (s_bad) {
        memcpy(s_P, nmpc_P0, sizeof(s_P));
        s_bad = 0;
    }
    memcpy(pz, s_z, sizeof(pz));
    memcpy(pP, s_P, sizeof(pP));
#endif
    c_arg[0] = s_z;
    c_arg[1] = s_P;
    c_arg[2] = y;
    c_res[0] = zc;
    c_res[1] = Pc;
    c_res[2] = yc;
    c_res[3] = Cc;
    call(nmpc_ekf_correct);
#if NMPC_EKF
    if (adopt(zc, Pc, yc, Cc)) {
        memcpy(s_prior_z, pz, sizeof(pz));
        memcpy(s_prior_P, pP, sizeof(pP));
        s_has_prior = 1;
    } else {
        s_bad = 1;
    }
#else
    memcpy(s_z, zc, sizeof(s_z));
#endif
}

/* NMPCController._reseed_guess: the estimate under a held input (constant if not finite) */
static void reseed(void)
{
    int i, j;
    static nmpc_real Zs[N * NZ];
    s_reseeds += 1;
    for (i = 0; i < NC; ++i) {
        for (j = 0; j < NU; ++j) {
            s_U[i * NU + j] = s_u[j];
        }
    }
    c_arg[0] = s_z;
    c_arg[1] = s_U;
    c_res[0] = Zs;
    call(nmpc_simulate);
    memcpy(s_Z, s_z, sizeof(s_z));
    memcpy(s_Z + NZ, Zs, sizeof(Zs));
    if (!finite(s_Z, (N + 1) * NZ)) {
        for (i = 0; i <= N; ++i) {
            memcpy(s_Z + i * NZ, s_z, sizeof(s_z));
        }
    }
    s_reseed = 0;
}

/* NMPCController's QP_DATA_LIMIT: a condensed QP whose Hessian or gradient (at dz0 = 0, r = 0)
 * has an entry beyond it counts as a failed linearisation (a singularity of the model's domain) */
#define NMPC_QP_DATA_LIMIT 1e20

static nmpc_real s_aZ[(N + 1) * NZ], s_aU[NC * NU]; /* the last guess whose QP was built */
static nmpc_real s_cZ[(N + 1) * NZ], s_cU[NC * NU]; /* a candidate guess */
static int s_has_anchor;
static int s_guess; /* the guess candidate of the last preparation (NMPC_GUESS_*) */

static int bounded(const nmpc_real* v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!(R_FABS(v[i]) <= R(NMPC_QP_DATA_LIMIT))) {
            return 0;
        }
    }
    return 1;
}

/* the condensed QP along the guess (Z, U): 1 when its data are finite and bounded */
static int build(const nmpc_real* Z, const nmpc_real* U)
{
    c_arg[0] = Z;
    c_arg[1] = U;
    c_arg[2] = s_u;
    c_res[0] = s_packed;
    call(nmpc_condensed_qp);
    return finite(s_packed, NMPC_NPACKED) && bounded(s_packed + NMPC_OFF_H, NQP * NQP)
           && bounded(s_packed + NMPC_OFF_Q0, NQP);
}

/* the guess (Z, U) adopted (candidate kind: NMPC_GUESS_*): the trajectory guess and the anchor
 * of later shortened guesses */
static int adopt_guess(const nmpc_real* Z, const nmpc_real* U, int kind)
{
    s_guess = kind;
    if (Z != s_Z) {
        memcpy(s_Z, Z, sizeof(s_aZ));
        memcpy(s_U, U, sizeof(s_aU));
    }
    memcpy(s_aZ, s_Z, sizeof(s_aZ));
    memcpy(s_aU, s_U, sizeof(s_aU));
    s_has_anchor = 1;
    s_reseed = 0;
    return 1;
}

/* the last candidate of NMPCController._guess_candidates: the last point whose linearisation was
 * finite (the anchor), unchanged, with its own first node, so that the estimate enters the QP as
 * the initial-state step dz0 = z - Z[0] (an estimate at which the model cannot be evaluated).
 * Returns 1 when its condensed QP is built (a re-seed, counted by the caller's reseed()). */
static int prepare_from_anchor(void)
{
    if (!s_has_anchor || !build(s_aZ, s_aU)) {
        return 0;
    }
    return adopt_guess(s_aZ, s_aU, NMPC_GUESS_ANCHOR);
}

/* preparation (NMPCController._guess_candidates, in its order): the shifted guess from the
 * estimate; it shortened to 1/2 and 1/4 of the way from the anchor; the estimate under a held
 * input (simulated, then constant); the anchor itself. Returns 1 when a condensed QP is built. */
static int prepare(void)
{
    int i, k, shifted_ok;
    static const nmpc_real fracs[2] = {R(0.5), R(0.25)};
    if (s_has_pending) {
        static nmpc_real last[NZ];
        predict();
        s_has_pending = 0;
        c_arg[0] = s_Z + N * NZ;
        c_arg[1] = s_U + (NC - 1) * NU;
        c_res[0] = last;
        call(nmpc_propagate);
        memmove(s_Z, s_Z + NZ, sizeof(nmpc_real) * N * NZ);
        memcpy(s_Z + N * NZ, last, sizeof(last));
        memmove(s_U, s_U + NU, sizeof(nmpc_real) * (NC - 1) * NU);
    }
    shifted_ok = !s_reseed && finite(s_Z, (N + 1) * NZ) && finite(s_U, NC * NU);
    if (shifted_ok) {
        memcpy(s_Z, s_z, sizeof(s_z));
        if (build(s_Z, s_U)) {
            return adopt_guess(s_Z, s_U, NMPC_GUESS_SHIFTED);
        }
        if (s_has_anchor) {
            for (k = 0; k < 2; ++k) {
                for (i = 0; i < (N + 1) * NZ; ++i) {
                    s_cZ[i] = s_aZ[i] + fracs[k] * (s_Z[i] - s_aZ[i]);
                }
                for (i = 0; i < NC * NU; ++i) {
                    s_cU[i] = s_aU[i] + fracs[k] * (s_U[i] - s_aU[i]);
                }
                memcpy(s_cZ, s_z, sizeof(s_z));
                if (build(s_cZ, s_cU)) {
                    return adopt_guess(s_cZ, s_cU, NMPC_GUESS_HALF + k);
                }
            }
        }
    }
    reseed(); /* the simulated hold (the constant guess when the hold is not finite) */
    if (build(s_Z, s_U)) {
        return adopt_guess(s_Z, s_U, NMPC_GUESS_HOLD);
    }
    for (i = 0; i <= N; ++i) { /* the constant guess */
        memcpy(s_Z + i * NZ, s_z, sizeof(s_z));
    }
    if (build(s_Z, s_U)) {
        return adopt_guess(s_Z, s_U, NMPC_GUESS_CONSTANT);
    }
    if (prepare_from_anchor()) {
        return 1;
    }
    reseed(); /* none: a re-seeded guess, and the step falls back (counted once) */
    s_reseeds -= 1;
    s_guess = NMPC_GUESS_NONE;
    return 0;
}

/* NMPCController._solve_sqp when the preparation built no QP: the RTI builds one in the feedback
 * phase along the guess with its first node at the corrected estimate (no anchor update, no
 * re-seed counted). Returns 1 when built (the guess then starts at the estimate: dz0 = 0). */
static int build_at_estimate(void)
{
    memcpy(s_cZ, s_Z, sizeof(s_cZ));
    memcpy(s_cZ, s_z, sizeof(s_z));
    if (!build(s_cZ, s_U)) {
        return 0;
    }
    memcpy(s_Z, s_cZ, sizeof(s_cZ));
    s_guess = NMPC_GUESS_ESTIMATE;
    return 1;
}

/* InnovationGate.check against the predicted output h(z_hat) (nmpc_output): pass when every
 * |y - h| <= gate; else reject, and after NMPC_REACQUIRE consecutive rejected samples that each
 * agree with the one before within the gate, re-acquire. */
#if NMPC_GATE
static int gate_check(const nmpc_real* y)
{
    static nmpc_real yh[NMPC_NMEAS];
    int i, ok = 1;
    c_arg[0] = s_z;
    c_res[0] = yh;
    call(nmpc_output);
    for (i = 0; i < NMPC_NMEAS; ++i) {
        if (!(R_FABS(y[i] - yh[i]) <= nmpc_gate[i])) {
            ok = 0;
        }
    }
    if (ok) {
        s_gated_n = 0;
        return NMPC_GATE_PASS;
    }
    for (i = 0; s_gated_n > 0 && i < NMPC_NMEAS; ++i) {
        if (!(R_FABS(y[i] - s_gated[i]) <= nmpc_gate[i])) {
            s_gated_n = 0;
        }
    }
    memcpy(s_gated, y, sizeof(s_gated));
    s_gated_n += 1;
    if (s_gated_n >= NMPC_REACQUIRE) {
        s_gated_n = 0;
        return NMPC_GATE_REACQUIRE;
    }
    return NMPC_GATE_REJECT;
}
#endif

#if NMPC_INIT_SAMPLES > 1
/* InnovationGate.initial: before the estimator is initialised, a sample passes once
 * NMPC_INIT_SAMPLES consecutive ones agree with each other within the gate */
static int gate_initial(const nmpc_real* y)
{
    int i;
    for (i = 0; s_cand_n > 0 && i < NMPC_NMEAS; ++i) {
        if (!(R_FABS(y[i] - s_cand[i]) <= nmpc_gate[i])) {
            s_cand_n = 0;
        }
    }
    memcpy(s_cand, y, sizeof(s_cand));
    s_cand_n += 1;
    if (s_cand_n >= NMPC_INIT_SAMPLES) {
        s_cand_n = 0;
        return 1;
    }
    return 0;
}
#endif

/* the shell's re-acquisition: the ladder's plan dropped, the estimator re-initialised with y
 * (DisturbanceEKF.reinitialize: P0, then the update; StateFeedback: z = y), a re-seed next */
static void reacquire(const nmpc_real* y)
{
    s_plan_len = 0;
#if NMPC_EKF
    memcpy(s_P, nmpc_P0, sizeof(s_P));
    s_bad = 0;
#endif
    correct(y);
    s_reseed = 1;
}

void nmpc_init_real(const nmpc_real* z0, const nmpc_real* u0, const nmpc_real* Z0,
                    const nmpc_real* U0)
{
    memcpy(s_z, z0, sizeof(s_z));
#if NMPC_EKF
    memcpy(s_P, nmpc_P0, sizeof(s_P));
#else
    memset(s_P, 0, sizeof(s_P));
#endif
    memcpy(s_u, u0, sizeof(s_u));
    memcpy(s_Z, Z0, sizeof(s_Z));
    memcpy(s_U, U0, sizeof(s_U));
    s_has_prior = s_bad = s_has_pending = s_reseed = s_plan_len = s_reseeds = 0;
    s_has_anchor = 0;
    s_guess = NMPC_GUESS_NONE;
#if NMPC_DAQP_WARM
    s_ws_valid = 0;
#endif
#if NMPC_GATE
    s_gated_n = 0;
#endif
#if NMPC_INIT_SAMPLES > 1
    s_cand_n = 0;
#endif
    s_initialized = NMPC_INIT_SAMPLES == 1;
}

int nmpc_step_real(const nmpc_real* y, int y_ok, const nmpc_real* r, int solve, nmpc_real* u,
                   nmpc_info* info)
{
    int i, j, k, flag = 0, iters = 0, built, accepted = 0, source, gate = NMPC_GATE_PASS;
    nmpc_real dz0[NZ], primal = NAN, du[NU];
    const nmpc_real* p = s_packed;
    built = prepare();
#if NMPC_INIT_SAMPLES > 1
    if (y_ok && !s_initialized) { /* the shell's gate before initialisation */
        if (gate_initial(y)) { /* NMPCController._estimate: reinitialize with y, re-seed */
            reacquire(y);
            s_initialized = 1;
        } else {
            gate = NMPC_GATE_WAIT;
        }
        y_ok = 0; /* used (or not a measurement) */
    }
#endif
#if NMPC_GATE
    if (y_ok) {
        gate = gate_check(y);
        if (gate == NMPC_GATE_REJECT) {
            y_ok = 0;
        }
    }
#endif
    if (gate == NMPC_GATE_REACQUIRE) {
        reacquire(y);
    } else if (y_ok) {
        correct(y);
    }
    if (!s_initialized) { /* never solve on an estimate no valid measurement has informed */
        solve = 0;
    }
    if (solve && !built) {
        built = build_at_estimate();
    }
    if (solve && built) {
        /* SubQP.vectors: q = q0 + Qr r + Qz dz0; h = h0 (no state dependence of input rows) */
        for (k = 0; k < NZ; ++k) {
            dz0[k] = s_z[k] - s_Z[k];
        }
        for (i = 0; i < NQP; ++i) {
            nmpc_real a = R(0.0), b = R(0.0);
            for (k = 0; k < NY; ++k) {
                a += p[NMPC_OFF_QR + k * NQP + i] * r[k];
            }
            for (k = 0; k < NZ; ++k) {
                b += p[NMPC_OFF_QZ + k * NQP + i] * dz0[k];
            }
            dq_f[i] = (p[NMPC_OFF_Q0 + i] + a) + b;
            for (j = 0; j < NQP; ++j) {
                dq_H[i * NQP + j] = p[NMPC_OFF_H + j * NQP + i];
            }
        }
        for (i = 0; i < NM; ++i) {
            nmpc_real h = p[NMPC_OFF_H0 + i];
            dq_bupper[i] = h < DAQP_INF ? h : DAQP_INF;
            for (j = 0; j < NQP; ++j) {
                dq_A[i * NQP + j] = nmpc_G[i * NQP + j];
            }
        }
        flag = qp_solve(&iters);
        if ((flag == 1 || flag == 2) && finite(dq_x, NQP)) {
            /* QPProblem.residuals primal: the largest violation of G x <= h; h_scale */
            nmpc_real worst = R(0.0), hs = R(0.0);
            for (i = 0; i < NM; ++i) {
                nmpc_real g = R(0.0), h = p[NMPC_OFF_H0 + i];
                for (j = 0; j < NQP; ++j) {
                    g += nmpc_G[i * NQP + j] * dq_x[j];
                }
                if (g - h > worst) {
                    worst = g - h;
                }
                if (isfinite(h) && R_FABS(h) > hs) {
                    hs = R_FABS(h);
                }
            }
            primal = worst;
            accepted = NMPC_ACCEPT && isfinite(primal) && primal <= R(NMPC_MAX_PRIMAL) * (R(1.0) + hs);
        }
    }
#if NMPC_DAQP_WARM
    if (!(solve && built)) { /* hook (ccondense): no solve, no working set to shift */
        s_ws_valid = 0;
    }
#endif
    if (accepted) {
        /* SubQP.step: U = U_lin + dU, Z = Z_lin + [dz0; Psi dz0 + Gam x + c] */
        const nmpc_real* W = p + NMPC_OFF_W;
        for (i = 0; i < NQP; ++i) {
            s_U[i] += dq_x[i];
        }
        for (k = 0; k < NZ; ++k) {
            s_Z[k] += dz0[k];
        }
        for (i = 0; i < N; ++i) {
            const nmpc_real* Wi = W + i * NCOL * NZ; /* column-major nz x ncol */
            for (k = 0; k < NZ; ++k) {
                nmpc_real a = R(0.0), b = R(0.0);
                for (j = 0; j < NZ; ++j) {
                    a += Wi[(NQP + j) * NZ + k] * dz0[j];
                }
                for (j = 0; j < NQP; ++j) {
                    b += Wi[j * NZ + k] * dq_x[j];
                }
                s_Z[(i + 1) * NZ + k] += (a + b) + Wi[(NCOL - 1) * NZ + k];
            }
        }
        memcpy(s_plan, s_U, sizeof(s_U));
        s_plan_len = NC;
        source = NMPC_SRC_QP;
    } else {
        s_reseed = 1;
        if (s_plan_len > 1) {
            memmove(s_plan, s_plan + NU, sizeof(nmpc_real) * (s_plan_len - 1) * NU);
            s_plan_len -= 1;
            source = NMPC_SRC_SHIFTED;
        } else {
            s_plan_len = 0;
            source = NMPC_SRC_HOLD;
        }
    }
    for (j = 0; j < NU; ++j) {
        /* InputConstraints.clamp in double (the limits are double): rate, then amplitude (a
         * non-finite move is no move); a float result is rounded toward the inside of the
         * limits (the nearest float of 0.7 is below 0.7) */
        double prev = (double)s_u[j], x;
        double d = source == NMPC_SRC_HOLD ? 0.0 : (double)s_plan[j] - prev;
        if (!isfinite(d)) {
            d = 0.0;
        }
        d = fmin(fmax(d, nmpc_du_min[j]), nmpc_du_max[j]);
        x = fmin(fmax(prev + d, nmpc_u_min[j]), nmpc_u_max[j]);
        du[j] = (nmpc_real)x;
#if NMPC_FLOAT
        if ((double)du[j] > x && ((double)du[j] > nmpc_u_max[j]
                                  || (double)du[j] - prev > nmpc_du_max[j])) {
            du[j] = nextafterf(du[j], -INFINITY);
        } else if ((double)du[j] < x && ((double)du[j] < nmpc_u_min[j]
                                         || (double)du[j] - prev < nmpc_du_min[j])) {
            du[j] = nextafterf(du[j], INFINITY);
        }
#endif
    }
    for (j = 0; j < NU; ++j) {
        s_u[j] = du[j];
        s_pending[j] = du[j];
        u[j] = du[j];
    }
    s_has_pending = 1;
    info->source = source;
    info->exitflag = flag;
    info->iterations = iters;
    info->primal = primal;
    info->reseeds = s_reseeds;
    info->accepted = accepted;
    info->gate = gate;
    info->guess = s_guess;
    info->initialized = s_initialized;
    return 0;
}

void nmpc_state_real(nmpc_real* z_hat, nmpc_real* Z, nmpc_real* U)
{
    memcpy(z_hat, s_z, sizeof(s_z));
    memcpy(Z, s_Z, sizeof(s_Z));
    memcpy(U, s_U, sizeof(s_U));
}

/* the double API (the Python run time, the host harness): converted at the boundary */
static void to_real(nmpc_real* dst, const double* src, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        dst[i] = (nmpc_real)src[i];
    }
}

static void to_double(double* dst, const nmpc_real* src, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        dst[i] = (double)src[i];
    }
}

void nmpc_init(const double* z0, const double* u0, const double* Z0, const double* U0)
{
    static nmpc_real z[NZ], u[NU], Zr[(N + 1) * NZ], Ur[NC * NU];
    to_real(z, z0, NZ);
    to_real(u, u0, NU);
    to_real(Zr, Z0, (N + 1) * NZ);
    to_real(Ur, U0, NC * NU);
    nmpc_init_real(z, u, Zr, Ur);
}

int nmpc_step(const double* y, int y_ok, const double* r, int solve, double* u, double* info)
{
    nmpc_real yr[NMPC_NMEAS], rr[NY], ur[NU];
    nmpc_info in;
    int rc;
    to_real(yr, y, NMPC_NMEAS);
    to_real(rr, r, NY);
    rc = nmpc_step_real(yr, y_ok, rr, solve, ur, &in);
    to_double(u, ur, NU);
    info[0] = in.source;
    info[1] = in.exitflag;
    info[2] = in.iterations;
    info[3] = (double)in.primal;
    info[4] = in.reseeds;
    info[5] = in.accepted;
    info[6] = in.gate;
    info[7] = in.guess;
    info[8] = in.initialized;
    return rc;
}

void nmpc_state(double* z_hat, double* Z, double* U)
{
    static nmpc_real z[NZ], Zr[(N + 1) * NZ], Ur[NC * NU];
    nmpc_state_real(z, Zr, Ur);
    to_double(z_hat, z, NZ);
    to_double(Z, Zr, (N + 1) * NZ);
    to_double(U, Ur, NC * NU);
}
