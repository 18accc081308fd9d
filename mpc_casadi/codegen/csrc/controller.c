/* The per-step algorithm of mpc_casadi.linear.controller.MPCController.make_step (fixed source):
 * input validation, observer, QP update + solve, accept-or-fallback ladder, clamp, time update. */
#include "mpcg_config.h"
#include "linalg.h"

#define NX MPCG_NX
#define NY MPCG_NY
#define NU MPCG_NU
#define NDU MPCG_NDU /* the Delta-U plan */
#define NQP MPCG_NQP /* QP variables: Delta-U, then the slacks of soft output rows */
#define D (MPCG(data))

/* QP glue of the variant (qp_hildreth.c or qp_osqp.c). */
int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev);
void MPCG(qp_reset_warm)(MPCG(workspace)* ws);
void MPCG(qp_init)(MPCG(workspace)* ws);

int MPCG(init)(MPCG(workspace)* ws)
{
    if (ws == 0) {
        return MPCG_ERR_NULL;
    }
    MPCG(qp_init)(ws);
    return MPCG(reset)(ws);
}

int MPCG(reset)(MPCG(workspace)* ws)
{
    int i;
    if (ws == 0) {
        return MPCG_ERR_NULL;
    }
    for (i = 0; i < NU; ++i) {
        ws->u[i] = D.u0[i];
    }
    for (i = 0; i < NX; ++i) {
        ws->x_hat[i] = MPCG_C(0.0);
    }
    for (i = 0; i < NY; ++i) {
        ws->innov[i] = MPCG_C(0.0);
        ws->r_last[i] = MPCG_C(0.0);
    }
    for (i = 0; i < NDU; ++i) {
        ws->plan[i] = MPCG_C(0.0);
    }
    for (i = 0; i < NQP; ++i) {
        ws->sol[i] = MPCG_C(0.0);
    }
    ws->initialized = 0;
    ws->has_r_last = 0;
    ws->plan_moves = 0;
    ws->gated_count = 0;
    ws->init_count = 0;
    for (i = 0; i < NY; ++i) {
        ws->gated_last[i] = MPCG_C(0.0);
        ws->init_last[i] = MPCG_C(0.0);
        ws->r_clip[i] = MPCG_C(0.0);
    }
    ws->count_reacquired = 0;
    ws->status = MPCG_ST_UNKNOWN;
    ws->iterations = 0;
    ws->source = MPCG_SRC_HOLD;
    ws->primal_residual = MPCG_C(0.0);
    ws->dual_residual = MPCG_C(0.0);
    ws->steps = 0;
    ws->count_qp = 0;
    ws->count_shifted = 0;
    ws->count_hold = 0;
    ws->count_invalid_measurement = 0;
    ws->count_invalid_setpoint = 0;
    for (i = 0; i < MPCG_NDIST_ALLOC; ++i) {
        ws->d_last[i] = MPCG_C(0.0);
        ws->dd[i] = MPCG_C(0.0);
    }
    ws->has_d_last = 0;
    ws->has_dd = 0;
    ws->count_invalid_disturbance = 0;
    ws->partial_mask = 0;
    ws->count_partial_measurement = 0;
    MPCG(qp_reset_warm)(ws);
    return MPCG_OK;
}

/* AugmentedObserver.make_step; y == 0 means no (valid) measurement. */
static void observer_correct(MPCG(workspace)* ws, const mpcg_real* y)
{
    int i;
    if (y != 0 && !ws->initialized) {
        for (i = 0; i < NY; ++i) {
            ws->x_hat[NX - NY + i] = y[i];
        }
        ws->initialized = 1;
    }
    if (y == 0) {
        for (i = 0; i < NY; ++i) {
            ws->innov[i] = MPCG_C(0.0);
        }
    } else {
        MPCG(gemv)(NY, NX, D.C, ws->x_hat, ws->tmp_y);
        for (i = 0; i < NY; ++i) {
            ws->innov[i] = y[i] - ws->tmp_y[i];
        }
    }
#if MPCG_FILTER_FORM
    MPCG(gemv)(NX, NY, D.L, ws->innov, ws->tmp_x);
    for (i = 0; i < NX; ++i) {
        ws->x_hat[i] = ws->x_hat[i] + ws->tmp_x[i];
    }
    for (i = 0; i < NY; ++i) {
        ws->innov[i] = MPCG_C(0.0);
    }
#endif
}

#if MPCG_PARTIAL
/* AugmentedObserver.make_step with an output mask: correct with the sampled outputs only,
 * through the gain of that mask (Lmask, zero columns for the missing outputs). */
static void observer_correct_partial(MPCG(workspace)* ws, const mpcg_real* y, int mask)
{
    int i;
    for (i = 0; i < NY; ++i) {
        ws->innov[i] = MPCG_C(0.0);
    }
    if (!ws->initialized) {
        ws->partial_mask = 0;
        return;
    }
    MPCG(gemv)(NY, NX, D.C, ws->x_hat, ws->tmp_y);
    for (i = 0; i < NY; ++i) {
        if ((mask >> i) & 1) {
            ws->innov[i] = y[i] - ws->tmp_y[i];
        }
    }
#if MPCG_FILTER_FORM
    MPCG(gemv)(NX, NY, &D.Lmask[(long)mask * NX * NY], ws->innov, ws->tmp_x);
    for (i = 0; i < NX; ++i) {
        ws->x_hat[i] = ws->x_hat[i] + ws->tmp_x[i];
    }
    for (i = 0; i < NY; ++i) {
        ws->innov[i] = MPCG_C(0.0);
    }
    ws->partial_mask = 0;
#else
    ws->partial_mask = mask;
#endif
}

/* MPCController._check_partial: the mask of a measurement with some (not all) outputs NaN and
 * no infinite entry, else 0 (complete, or invalid as a whole). */
static int partial_mask_of(const mpcg_real* y)
{
    int i, mask = 0, missing = 0;
    for (i = 0; i < NY; ++i) {
        if (isnan(y[i])) {
            missing++;
        } else if (!isfinite(y[i])) {
            return 0;
        } else {
            mask |= 1 << i;
        }
    }
    return (missing > 0 && missing < NY) ? mask : 0;
}

/* the innovation gate on the sampled outputs of a partial measurement */
static int partial_plausible(MPCG(workspace)* ws, const mpcg_real* y, int mask)
{
    int i;
    if (!MPCG_GATE_ENABLED || !ws->initialized) {
        return 1;
    }
    MPCG(gemv)(NY, NX, D.C, ws->x_hat, ws->tmp_y);
    for (i = 0; i < NY; ++i) {
        if ((mask >> i) & 1) {
            mpcg_real d = y[i] - ws->tmp_y[i];
            d = d < MPCG_C(0.0) ? -d : d;
            if (!(d <= D.max_innovation[i])) {
                return 0;
            }
        }
    }
    return 1;
}
#endif

/* AugmentedObserver.predict: x = A x + B du + L innov. */
static void observer_predict(MPCG(workspace)* ws, const mpcg_real* du)
{
    int i;
    const mpcg_real* gain = D.L;
#if MPCG_PARTIAL
    if (ws->partial_mask) {
        gain = &D.Lmask[(long)ws->partial_mask * NX * NY];
    }
    ws->partial_mask = 0;
#endif
    MPCG(gemv)(NX, NX, D.A, ws->x_hat, ws->tmp_x);
    MPCG(gemv)(NX, NU, D.B, du, ws->tmp_x2);
    for (i = 0; i < NX; ++i) {
        ws->tmp_x[i] = ws->tmp_x[i] + ws->tmp_x2[i];
    }
    MPCG(gemv)(NX, NY, gain, ws->innov, ws->tmp_x2);
    for (i = 0; i < NX; ++i) {
        ws->x_hat[i] = ws->tmp_x[i] + ws->tmp_x2[i];
    }
#if MPCG_NDIST > 0
    /* the measured disturbance's move: x += B_da dd */
    if (ws->has_dd) {
        MPCG(gemv)(NX, MPCG_NDIST, D.Bda, ws->dd, ws->tmp_x2);
        for (i = 0; i < NX; ++i) {
            ws->x_hat[i] = ws->x_hat[i] + ws->tmp_x2[i];
        }
    }
#endif
    for (i = 0; i < NY; ++i) {
        ws->innov[i] = MPCG_C(0.0);
    }
}

/* MPCController._disturbance_move, for the next step */
/* MPCController._check_signal: 1 when lo[i] <= v[i] <= hi[i] for every i (0 for NaN). */
static int in_range(int n, const mpcg_real* v, const mpcg_real* lo, const mpcg_real* hi)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!(v[i] >= lo[i] && v[i] <= hi[i])) {
            return 0;
        }
    }
    return 1;
}

int MPCG(set_disturbance)(MPCG(workspace)* ws, const mpcg_real* d)
{
    if (ws == 0 || d == 0) {
        return MPCG_ERR_NULL;
    }
#if MPCG_NDIST > 0
    {
        int i;
        int ok = 1;
        for (i = 0; i < MPCG_NDIST; ++i) { /* +-DEFAULT_PLAUSIBLE_MAGNITUDE, as in Python */
            ok = ok && d[i] >= -D.plausible_magnitude && d[i] <= D.plausible_magnitude;
        }
        if (!ok) {
            if (MPCG_ON_INVALID_RAISE) {
                return MPCG_ERR_INVALID_INPUT;
            }
            ws->count_invalid_disturbance++;
            ws->has_dd = 0;
            return MPCG_FLAG_INVALID_DISTURBANCE;
        }
        ws->has_dd = ws->has_d_last;
        for (i = 0; i < MPCG_NDIST; ++i) {
            if (ws->has_d_last) {
                ws->dd[i] = d[i] - ws->d_last[i];
            }
            ws->d_last[i] = d[i];
        }
        ws->has_d_last = 1;
        return MPCG_OK;
    }
#else
    return MPCG_ERR_NO_DISTURBANCE;
#endif
}

/* MPCController._plausible: innovation gate with re-acquisition. */
static int plausible(MPCG(workspace)* ws, const mpcg_real* y)
{
    int i, inside = 1, agree = 1;
    if (!MPCG_GATE_ENABLED) {
        return 1;
    }
    if (!ws->initialized) {
        /* start only on MPCG_INIT_SAMPLES consecutive samples that agree within the gate */
        if (ws->init_count > 0) {
            for (i = 0; i < NY; ++i) {
                mpcg_real d = y[i] - ws->init_last[i];
                d = d < MPCG_C(0.0) ? -d : d;
                if (!(d <= D.max_innovation[i])) {
                    agree = 0;
                }
            }
            if (!agree) {
                ws->init_count = 0;
            }
        }
        for (i = 0; i < NY; ++i) {
            ws->init_last[i] = y[i];
        }
        ws->init_count++;
        if (ws->init_count >= MPCG_INIT_SAMPLES) {
            ws->init_count = 0;
            return 1;
        }
        return 0;
    }
    MPCG(gemv)(NY, NX, D.C, ws->x_hat, ws->tmp_y);
    for (i = 0; i < NY; ++i) {
        mpcg_real d = y[i] - ws->tmp_y[i];
        d = d < MPCG_C(0.0) ? -d : d;
        if (!(d <= D.max_innovation[i])) {
            inside = 0;
        }
    }
    if (inside) {
        ws->gated_count = 0;
        return 1;
    }
    if (ws->gated_count > 0) {
        for (i = 0; i < NY; ++i) {
            mpcg_real d = y[i] - ws->gated_last[i];
            d = d < MPCG_C(0.0) ? -d : d;
            if (!(d <= D.max_innovation[i])) {
                agree = 0;
            }
        }
        if (!agree) {
            ws->gated_count = 0;
        }
    }
    for (i = 0; i < NY; ++i) {
        ws->gated_last[i] = y[i];
    }
    ws->gated_count++;
    if (ws->gated_count >= MPCG_REACQUIRE_AFTER) {
        ws->gated_count = 0;
        /* AugmentedObserver.reinitialize */
        for (i = 0; i < NX; ++i) {
            ws->x_hat[i] = MPCG_C(0.0);
        }
        for (i = 0; i < NY; ++i) {
            ws->x_hat[NX - NY + i] = y[i];
            ws->innov[i] = MPCG_C(0.0);
        }
        ws->initialized = 1;
        ws->plan_moves = 0;
        MPCG(qp_reset_warm)(ws);
        ws->count_reacquired++;
        return 1;
    }
    return 0;
}

/* MPCController._accepted */
static int accepted(MPCG(workspace)* ws, int status)
{
    int i;
    mpcg_real scale = MPCG_C(0.0);
    if (!((MPCG_ACCEPT_MASK >> status) & 1) || !MPCG(all_finite)(NQP, ws->sol)) {
        return 0;
    }
    for (i = 0; i < MPCG_NH; ++i) {
        mpcg_real v = ws->h[i];
        if (isfinite(v)) {
            v = v < MPCG_C(0.0) ? -v : v;
            if (v > scale) {
                scale = v;
            }
        }
    }
    scale = MPCG_C(1.0) + scale;
    return ws->primal_residual <= D.max_primal_residual * scale;
}

int MPCG(step)(MPCG(workspace)* ws, const mpcg_real* y, const mpcg_real* r, mpcg_real* u_out)
{
    int i, y_ok, r_ok, status, source, solved = 0, flags = 0, mask = 0;
    const mpcg_real* r_use = 0;
    if (ws == 0 || y == 0 || r == 0 || u_out == 0) {
        return MPCG_ERR_NULL;
    }
    y_ok = in_range(NY, y, D.output_min, D.output_max);
#if MPCG_PARTIAL
    if (!y_ok) {
        mask = partial_mask_of(y); /* NaN in some outputs: no sample of those this period */
    }
#endif
    r_ok = in_range(NY, r, D.setpoint_valid_min, D.setpoint_valid_max);
    if (MPCG_ON_INVALID_RAISE && ((!y_ok && !mask) || !r_ok)) {
        for (i = 0; i < NU; ++i) {
            u_out[i] = ws->u[i];
        }
        return MPCG_ERR_INVALID_INPUT;
    }
#if MPCG_PARTIAL
    if (mask) {
        if (partial_plausible(ws, y, mask)) {
            ws->count_partial_measurement++;
        } else {
            mask = 0; /* a partial sample outside the gate is skipped (no re-acquisition) */
        }
    }
#endif
    if (y_ok && !plausible(ws, y)) {
        y_ok = 0;
    }
    if (!y_ok && !mask) {
        ws->count_invalid_measurement++;
        flags |= MPCG_FLAG_INVALID_MEASUREMENT;
    }
    if (!r_ok) {
        ws->count_invalid_setpoint++;
        flags |= MPCG_FLAG_INVALID_SETPOINT;
    } else {
        r_use = r;
#if MPCG_CLIP_SETPOINT
        /* FallbackSettings.setpoint_min/max: a finite set-point is clipped into its range */
        for (i = 0; i < NY; ++i) {
            mpcg_real v = r[i] < D.setpoint_min[i] ? D.setpoint_min[i] : r[i];
            ws->r_clip[i] = v > D.setpoint_max[i] ? D.setpoint_max[i] : v;
        }
        r_use = ws->r_clip;
#endif
    }
    if (r_use == 0 && ws->has_r_last) {
        r_use = ws->r_last;
    }
#if MPCG_PARTIAL
    if (mask) {
        observer_correct_partial(ws, y, mask);
    } else {
        observer_correct(ws, y_ok ? y : 0);
    }
#else
    observer_correct(ws, y_ok ? y : 0);
#endif
    for (i = 0; i < NX; ++i) {
        ws->x_step[i] = ws->x_hat[i];
    }
    for (i = 0; i < NU; ++i) {
        ws->u_prev[i] = ws->u[i];
    }
    ws->iterations = 0;
    status = MPCG_ST_INVALID_INPUT;
    ws->primal_residual = (mpcg_real)HUGE_VAL;
    /* never solve on an estimate that no valid measurement has ever informed */
    if (r_use != 0 && ws->initialized) {
        solved = 1;
        if (r_use != ws->r_last) {
            for (i = 0; i < NY; ++i) {
                ws->r_last[i] = r_use[i];
            }
        }
        ws->has_r_last = 1;
        status = MPCG(qp_solve)(ws, ws->x_hat, ws->r_last, ws->u_prev);
    }
    /* MPCController._choose: the plan is formulation.delta_u(sol), the first NDU entries */
    if (solved && accepted(ws, status)) {
#if MPCG_HAS_T
        /* CondensedFormulation.delta_u with a move matrix: plan = T theta */
        for (i = 0; i < NDU; ++i) {
            int j;
            mpcg_real s = MPCG_C(0.0);
            for (j = 0; j < MPCG_NTH; ++j) {
                s += D.T[(long)i * MPCG_NTH + j] * ws->sol[j];
            }
            ws->du_plan[i] = s;
            ws->plan[i] = s;
        }
#else
        for (i = 0; i < NDU; ++i) {
            ws->du_plan[i] = ws->sol[i];
            ws->plan[i] = ws->sol[i];
        }
#endif
        ws->plan_moves = MPCG_NC_HORIZON;
        source = MPCG_SRC_QP;
    } else {
        MPCG(qp_reset_warm)(ws);
        if (ws->plan_moves > 1) {
            for (i = 0; i < NDU - NU; ++i) {
                ws->plan[i] = ws->plan[i + NU];
            }
            for (i = NDU - NU; i < NDU; ++i) {
                ws->plan[i] = MPCG_C(0.0);
            }
            for (i = 0; i < NDU; ++i) {
                ws->du_plan[i] = ws->plan[i];
            }
            ws->plan_moves--;
            source = MPCG_SRC_SHIFTED;
        } else {
            ws->plan_moves = 0;
            for (i = 0; i < NDU; ++i) {
                ws->du_plan[i] = MPCG_C(0.0);
            }
            source = MPCG_SRC_HOLD;
        }
    }
    /* InputConstraints.clamp */
    for (i = 0; i < NU; ++i) {
        mpcg_real du = ws->du_plan[i];
        mpcg_real u;
        if (!isfinite(du)) {
            du = MPCG_C(0.0);
        }
        du = du < D.du_min[i] ? D.du_min[i] : du;
        du = du > D.du_max[i] ? D.du_max[i] : du;
        u = ws->u_prev[i] + du;
        u = u < D.u_min[i] ? D.u_min[i] : u;
        u = u > D.u_max[i] ? D.u_max[i] : u;
        ws->u[i] = u;
        ws->du_applied[i] = u - ws->u_prev[i];
    }
    observer_predict(ws, ws->du_applied);
    ws->has_dd = 0;
    ws->status = status;
    ws->source = source;
    ws->steps++;
    if (source == MPCG_SRC_QP) {
        ws->count_qp++;
    } else if (source == MPCG_SRC_SHIFTED) {
        ws->count_shifted++;
    } else {
        ws->count_hold++;
    }
    for (i = 0; i < NU; ++i) {
        u_out[i] = ws->u[i];
    }
    return flags;
}

int MPCG(iterations)(const MPCG(workspace)* ws)
{
    return ws ? ws->iterations : 0;
}

int MPCG(solver_status)(const MPCG(workspace)* ws)
{
    return ws ? ws->status : MPCG_ST_UNKNOWN;
}

int MPCG(source)(const MPCG(workspace)* ws)
{
    return ws ? ws->source : MPCG_SRC_HOLD;
}

const mpcg_real* MPCG(state_estimate)(const MPCG(workspace)* ws)
{
    return ws ? ws->x_hat : 0;
}

const mpcg_real* MPCG(step_estimate)(const MPCG(workspace)* ws)
{
    return ws ? ws->x_step : 0;
}

const mpcg_real* MPCG(planned_moves)(const MPCG(workspace)* ws)
{
    return ws ? ws->du_plan : 0;
}

const mpcg_real* MPCG(residual)(const MPCG(workspace)* ws)
{
    return ws ? &ws->primal_residual : 0;
}

const int* MPCG(step_info)(const MPCG(workspace)* ws)
{
    return ws ? &ws->status : 0;
}

const long* MPCG(counts)(const MPCG(workspace)* ws)
{
    return ws ? &ws->steps : 0;
}
