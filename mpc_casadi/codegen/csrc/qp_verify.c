/* QPProblem.residuals (G x <= h rows only) and VerifySettings.failures, the operations in the
 * order of mpc_casadi/qp.py and mpc_casadi/backend.py (fixed source, copied verbatim). */
#include "qp_verify.h"
#include "linalg.h"

static mpcg_real absr(mpcg_real v)
{
    return v < MPCG_C(0.0) ? -v : v;
}

/* Python's max(a, b): b only when b > a (a NaN b is ignored, as there). */
static mpcg_real maxr(mpcg_real a, mpcg_real b)
{
    return b > a ? b : a;
}

/* ||v||_inf with NaN propagating, as np.abs(v).max() (0 for n == 0). */
static mpcg_real amax(int n, const mpcg_real* v)
{
    int i;
    mpcg_real m = MPCG_C(0.0);
    for (i = 0; i < n; ++i) {
        mpcg_real a = absr(v[i]);
        if (a != a) {
            return a;
        }
        if (a > m) {
            m = a;
        }
    }
    return m;
}

/* largest finite |h_i| (backend._inf_norm, qp._finite_amax) */
static mpcg_real finite_amax(int m, const mpcg_real* h)
{
    int i;
    mpcg_real best = MPCG_C(0.0);
    for (i = 0; i < m; ++i) {
        if (isfinite(h[i]) && absr(h[i]) > best) {
            best = absr(h[i]);
        }
    }
    return best;
}

/* rows times x with four partial sums per row (the check's products are not latency-bound
 * chains; the result differs from a one-chain sum by rounding only) */
static void gemv4(int m, int n, const mpcg_real* M, const mpcg_real* x, mpcg_real* out)
{
    int i, j;
    for (i = 0; i < m; ++i) {
        const mpcg_real* Mi = M + (long)i * n;
        mpcg_real s0 = MPCG_C(0.0), s1 = MPCG_C(0.0), s2 = MPCG_C(0.0), s3 = MPCG_C(0.0);
        for (j = 0; j + 3 < n; j += 4) {
            s0 += Mi[j] * x[j];
            s1 += Mi[j + 1] * x[j + 1];
            s2 += Mi[j + 2] * x[j + 2];
            s3 += Mi[j + 3] * x[j + 3];
        }
        for (; j < n; ++j) {
            s0 += Mi[j] * x[j];
        }
        out[i] = (s0 + s1) + (s2 + s3);
    }
}

void MPCG(qp_residuals)(MPCG(workspace)* ws, int n, int m, const mpcg_real* P,
                        const mpcg_real* G, const mpcg_real* q, const mpcg_real* x,
                        const mpcg_real* z, mpcg_real* tn, mpcg_real* tnm)
{
    int i;
    const mpcg_real* h = ws->h;
    mpcg_real primal = MPCG_C(0.0), xPx = MPCG_C(0.0), qx = MPCG_C(0.0), gap;
    mpcg_real d_scale, g_scale, p_scale = MPCG_C(0.0), compl = MPCG_C(0.0), sign = MPCG_C(0.0);
    ws->primal_scale = MPCG_C(0.0);
    ws->dual_scale = MPCG_C(0.0);
    ws->gap_scale = MPCG_C(0.0);
    if (!MPCG(all_finite)(n, x)) {
        ws->primal_residual = (mpcg_real)HUGE_VAL;
        ws->dual_residual = (mpcg_real)HUGE_VAL;
        ws->duality_gap = (mpcg_real)HUGE_VAL;
        ws->complementarity = (mpcg_real)HUGE_VAL;
        ws->sign_violation = (mpcg_real)HUGE_VAL;
        return;
    }
    gemv4(n, n, P, x, tn); /* Px */
    for (i = 0; i < n; ++i) {
        xPx += x[i] * tn[i];
        qx += q[i] * x[i];
    }
    gap = xPx + qx;
    d_scale = maxr(amax(n, tn), amax(n, q));
    g_scale = maxr(absr(xPx), absr(qx));
    for (i = 0; i < n; ++i) {
        tn[i] = tn[i] + q[i]; /* grad = Px + q */
    }
    if (m > 0) {
        int any = 0;
        mpcg_real smin = (mpcg_real)HUGE_VAL, zmin = (mpcg_real)HUGE_VAL, z_sign;
        gemv4(m, n, G, x, tnm); /* Gx; slack = h - Gx */
        for (i = 0; i < m; ++i) {
            mpcg_real s = h[i] - tnm[i];
            if (s < smin) {
                smin = s;
            }
            if (z[i] < zmin) {
                zmin = z[i];
            }
            any |= z[i] != MPCG_C(0.0);
        }
        primal = maxr(primal, -smin);
        p_scale = maxr(p_scale, maxr(amax(m, tnm), finite_amax(m, h)));
        z_sign = -zmin;
        if (z_sign < MPCG_C(0.0) || any) { /* all-zero multipliers: nothing more to add */
            mpcg_real hz = MPCG_C(0.0);
            for (i = 0; i < m; ++i) {
                if (isfinite(h[i])) {
                    hz += h[i] * z[i];
                    compl = maxr(compl, absr(z[i] * (h[i] - tnm[i])));
                } else {
                    sign = maxr(sign, absr(z[i])); /* a multiplier on an absent row */
                }
            }
            MPCG(gemv_t)(m, n, G, z, tnm); /* G^T z */
            for (i = 0; i < n; ++i) {
                tn[i] = tn[i] + tnm[i];
            }
            d_scale = maxr(d_scale, amax(n, tnm));
            gap += hz;
            g_scale = maxr(g_scale, absr(hz));
        }
        sign = maxr(sign, z_sign);
    }
    ws->primal_residual = primal;
    ws->dual_residual = amax(n, tn);
    ws->duality_gap = absr(gap);
    ws->complementarity = compl;
    ws->sign_violation = sign;
    ws->primal_scale = p_scale;
    ws->dual_scale = d_scale;
    ws->gap_scale = g_scale;
}

int MPCG(qp_passes)(const MPCG(workspace)* ws, int n, int m, const mpcg_real* q,
                    mpcg_real eps_abs, mpcg_real eps_rel, mpcg_real eps_gap_rel, int check_dual)
{
    mpcg_real data_scale = MPCG_C(1.0) + finite_amax(m, ws->h);
    mpcg_real q_scale = MPCG_C(1.0) + amax(n, q);
    mpcg_real ps = ws->primal_scale < data_scale ? ws->primal_scale : data_scale;
    if (!(ws->primal_residual <= eps_abs + eps_rel * ps)) {
        return 0;
    }
    if (check_dual) {
        mpcg_real ds = ws->dual_scale < q_scale ? ws->dual_scale : q_scale;
        mpcg_real d_tol = eps_abs + eps_rel * ds;
        /* VerifySettings.failures: floor eps_abs (1 + dual_scale)(1 + primal_scale) */
        mpcg_real g_tol = eps_abs * (MPCG_C(1.0) + ws->dual_scale)
                          * (MPCG_C(1.0) + ws->primal_scale);
        g_tol += eps_gap_rel * ws->gap_scale;
        if (!(ws->dual_residual <= d_tol) || !(ws->sign_violation <= d_tol)
            || !(ws->duality_gap <= g_tol) || !(ws->complementarity <= g_tol)) {
            return 0;
        }
    }
    return 1;
}
