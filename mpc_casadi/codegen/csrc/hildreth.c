/* Hildreth's QP procedure, the same operations in the same order as solvers/hildreth.py
 * (HildrethBackend._solve, _sweeps, _is_certificate), QPProblem.residuals and
 * QPBackend._verified with VerifySettings.failures (fixed source). */
#include "hildreth.h"
#include <math.h>
#include "linalg.h"
#include "qp_verify.h"

#define NQP MPCG_NQP /* QP variables: Delta-U, then the slacks */
#define NM MPCG_NM
#define D (MPCG(data))

static mpcg_real mpcg_abs(mpcg_real v)
{
    return v < MPCG_C(0.0) ? -v : v;
}

void MPCG(hildreth_reset_warm)(MPCG(workspace)* ws)
{
    ws->has_warm = 0;
}

#if MPCG_NM > 0
/* _is_certificate: d = max(lam - before, 0) is a Farkas certificate of primal infeasibility. */
static int is_certificate(MPCG(workspace)* ws)
{
    int i;
    mpcg_real size = MPCG_C(0.0), gtd_max = MPCG_C(0.0), hd = MPCG_C(0.0);
    const mpcg_real eps = D.infeas_tol;
    mpcg_real* d = ws->before; /* reused: before is not needed after the test */
    for (i = 0; i < NM; ++i) {
        mpcg_real di = ws->lam[i] - ws->before[i];
        d[i] = di > MPCG_C(0.0) ? di : MPCG_C(0.0);
        if (i == 0 || d[i] > size) {
            size = d[i];
        }
    }
    if (!(size > MPCG_C(0.0))) {
        return 0;
    }
    MPCG(gemv_t)(NM, NQP, D.G, d, ws->tmp); /* G^T d */
    for (i = 0; i < NQP; ++i) {
        mpcg_real a = mpcg_abs(ws->tmp[i]);
        if (i == 0 || a > gtd_max) {
            gtd_max = a;
        }
    }
    for (i = 0; i < NM; ++i) {
        mpcg_real hi = isfinite(ws->h[i]) ? ws->h[i] : MPCG_C(0.0);
        hd += hi * d[i];
    }
    return gtd_max <= eps * size && hd < -eps * size;
}

#if MPCG_FINISH
/* Row k of the Cholesky factor L of H over act[0..k-1] and row i (HildrethBackend: _chol_row);
 * 0 when row i is dependent (pivot <= 1e-10 H_ii). */
static int chol_add(MPCG(workspace)* ws, int k, int i)
{
    mpcg_real* L = ws->fin_L;
    const int* act = ws->fin_act;
    mpcg_real hii = D.H[(long)i * NM + i];
    mpcg_real piv = hii;
    int a, b;
    for (a = 0; a < k; ++a) {
        mpcg_real c = D.H[(long)act[a] * NM + i];
        for (b = 0; b < a; ++b) {
            c = c - L[a * NQP + b] * L[k * NQP + b];
        }
        c = c / L[a * NQP + a];
        L[k * NQP + a] = c;
        piv = piv - c * c;
    }
    if (!(piv > MPCG_C(1e-10) * hii)) {
        return 0;
    }
    L[k * NQP + k] = (mpcg_real)sqrt((double)piv);
    return 1;
}

static int refactor(MPCG(workspace)* ws, int k)
{
    int a;
    for (a = 0; a < k; ++a) {
        if (!chol_add(ws, a, ws->fin_act[a])) {
            return 0;
        }
    }
    return 1;
}

/* HildrethBackend._finish (the compiled kernel's mpc_casadi_hildreth_finish): exact multipliers
 * on the set detected in lam, accepted when they satisfy KKT; written into lam. */
static int finish(MPCG(workspace)* ws)
{
    const mpcg_real* lam = ws->lam;
    mpcg_real* L = ws->fin_L;
    mpcg_real* v = ws->fin_v;
    int* act = ws->fin_act;
    int* cand = ws->fin_cand;
    int nc = 0, k = 0, r, a, b, it;
    mpcg_real kmax = MPCG_C(0.0), tol;
    for (r = 0; r < ws->n_rows; ++r) {
        int i = ws->rows[r], pos;
        mpcg_real ak = mpcg_abs(ws->K[i]);
        if (r == 0 || ak > kmax) {
            kmax = ak;
        }
        if (!(lam[i] > MPCG_C(0.0))) {
            continue;
        }
        pos = nc;
        while (pos > 0 && lam[cand[pos - 1]] < lam[i]) {
            cand[pos] = cand[pos - 1];
            --pos;
        }
        cand[pos] = i;
        ++nc;
    }
    tol = D.finish_tol * (MPCG_C(1.0) + kmax);
    for (r = 0; r < nc && k < NQP; ++r) {
        if (chol_add(ws, k, cand[r])) {
            act[k++] = cand[r];
        }
    }
    if (k == 0) {
        return 0;
    }
    for (it = 0; it < 4 * NQP + 4; ++it) {
        int worst = -1, amin = 0;
        mpcg_real smin = MPCG_C(0.0);
        for (a = 0; a < k; ++a) {
            mpcg_real t = -ws->K[act[a]];
            for (b = 0; b < a; ++b) {
                t = t - L[a * NQP + b] * v[b];
            }
            v[a] = t / L[a * NQP + a];
        }
        for (a = k - 1; a >= 0; --a) {
            mpcg_real t = v[a];
            for (b = a + 1; b < k; ++b) {
                t = t - L[b * NQP + a] * v[b];
            }
            v[a] = t / L[a * NQP + a];
        }
        for (a = 1; a < k; ++a) {
            if (v[a] < v[amin]) {
                amin = a;
            }
        }
        if (!(v[amin] > MPCG_C(0.0))) {
            for (a = amin; a < k - 1; ++a) {
                act[a] = act[a + 1];
            }
            --k;
            if (k == 0 || !refactor(ws, k)) {
                return 0;
            }
            continue;
        }
        for (r = 0; r < ws->n_rows; ++r) {
            int j = ws->rows[r];
            mpcg_real t = ws->K[j];
            for (a = 0; a < k; ++a) {
                t = t + D.H[(long)j * NM + act[a]] * v[a];
            }
            if (worst < 0 || t < smin) {
                worst = j;
                smin = t;
            }
        }
        if (smin >= -tol) {
            for (r = 0; r < NM; ++r) {
                ws->lam[r] = MPCG_C(0.0);
            }
            for (a = 0; a < k; ++a) {
                ws->lam[act[a]] = v[a];
            }
            return k;
        }
        for (a = 0; a < k; ++a) {
            if (act[a] == worst) {
                return 0;
            }
        }
        if (k >= NQP) {
            for (a = amin; a < k - 1; ++a) {
                act[a] = act[a + 1];
            }
            --k;
            if (!refactor(ws, k)) {
                return 0;
            }
        }
        if (!chol_add(ws, k, worst)) {
            return 0;
        }
        act[k++] = worst;
    }
    return 0;
}
#endif

/* _sweeps: Gauss-Seidel over the used rows, g = H lam kept up to date; with MPCG_FINISH the
 * detected active set is finished exactly once it settles (HildrethSettings.finish). */
static int sweeps(MPCG(workspace)* ws, int* iters)
{
    int it, k, i, j, any = 0;
    const int max_iter = MPCG_MAX_ITER;
    const int check = MPCG_INFEAS_EVERY;
#if MPCG_FINISH
    int settle = MPCG_FINISH_AFTER, next_try = 2 * MPCG_FINISH_AFTER, steady = 0;
#endif
    mpcg_real* lam = ws->lam;
    mpcg_real* g = ws->g;
    for (i = 0; i < NM; ++i) {
        if (lam[i] != MPCG_C(0.0)) {
            any = 1;
        }
    }
    if (any) {
        MPCG(gemv)(NM, NM, D.H, lam, g);
    } else {
        for (i = 0; i < NM; ++i) {
            g[i] = MPCG_C(0.0);
        }
    }
    for (it = 1; it <= max_iter; ++it) {
        const int testing = (it % check == 0) || (it == max_iter);
        mpcg_real d2 = MPCG_C(0.0);
#if MPCG_FINISH
        int crossed = 0;
#endif
        if (testing) {
            for (i = 0; i < NM; ++i) {
                ws->before[i] = lam[i];
            }
        }
        for (k = 0; k < ws->n_rows; ++k) {
            const mpcg_real* Hi;
            mpcg_real li, nw, d;
            i = ws->rows[k];
            li = lam[i];
#if MPCG_OVERRELAX
            nw = li - D.omega * ((ws->K[i] + g[i]) / D.H_diag[i]);
#else
            nw = li - (ws->K[i] + g[i]) / D.H_diag[i];
#endif
            if (nw < MPCG_C(0.0)) {
                nw = MPCG_C(0.0);
            }
            d = nw - li;
            if (d != MPCG_C(0.0)) {
#if MPCG_FINISH
                crossed |= (li > MPCG_C(0.0)) != (nw > MPCG_C(0.0));
#endif
                lam[i] = nw;
                d2 += d * d;
                Hi = D.H + (long)i * NM;
                for (j = 0; j < NM; ++j) {
                    g[j] = g[j] + d * Hi[j];
                }
            }
        }
        if (d2 < D.tol) {
            *iters = it;
            return MPCG_ST_SOLVED;
        }
        if (d2 != d2 || !isfinite(d2)) {
            *iters = it;
            return MPCG_ST_NUMERICAL_ERROR;
        }
        if (testing && is_certificate(ws)) {
            *iters = it;
            return MPCG_ST_PRIMAL_INFEASIBLE;
        }
#if MPCG_FINISH
        steady = crossed ? 0 : steady + 1;
        if (steady >= settle || it >= next_try) {
            if (finish(ws)) {
                *iters = it;
                return MPCG_ST_SOLVED;
            }
            settle = 2 * settle;
            next_try = 2 * it;
            steady = 0;
        }
#endif
    }
    *iters = max_iter;
    return MPCG_ST_MAX_ITER;
}
#endif

static int has_iterate(int status)
{
    return status == MPCG_ST_SOLVED || status == MPCG_ST_SOLVED_INACCURATE
           || status == MPCG_ST_MAX_ITER;
}

/* QPProblem.residuals with z = lam, then the SOLVED check of QPBackend._verified
 * (VerifySettings.failures). `known` (the 0-sweep answer x_unc, lam = 0): the residuals
 * HildrethBackend._unconstrained passes as known_residuals (primal max(0, -min K), the others
 * and the scales 0). */
static int verified_known(MPCG(workspace)* ws, int status, int known)
{
    if (known) {
        int i;
        mpcg_real kmin = (mpcg_real)HUGE_VAL;
        for (i = 0; i < NM; ++i) {
            if (ws->K[i] < kmin) {
                kmin = ws->K[i];
            }
        }
        ws->primal_residual = (NM > 0 && -kmin > MPCG_C(0.0)) ? -kmin : MPCG_C(0.0);
        ws->dual_residual = MPCG_C(0.0);
        ws->duality_gap = MPCG_C(0.0);
        ws->complementarity = MPCG_C(0.0);
        ws->sign_violation = MPCG_C(0.0);
        ws->primal_scale = MPCG_C(0.0);
        ws->dual_scale = MPCG_C(0.0);
        ws->gap_scale = MPCG_C(0.0);
    } else {
        MPCG(qp_residuals)(ws, NQP, NM, D.P, D.G, ws->q, ws->sol, ws->lam, ws->tmp2, ws->tmp);
    }
    if (status == MPCG_ST_SOLVED
        && !MPCG(qp_passes)(ws, NQP, NM, ws->q, D.eps_abs, D.eps_rel, D.eps_gap_rel,
                            MPCG_CHECK_DUAL)) {
        status = MPCG_ST_SOLVED_INACCURATE;
    }
    if (!has_iterate(status)) {
        ws->has_warm = 0;
    }
    return status;
}

static int verified(MPCG(workspace)* ws, int status)
{
    return verified_known(ws, status, 0);
}

int MPCG(hildreth_solve)(MPCG(workspace)* ws)
{
    int i;
    int status;
    /* x_unc = -P^-1 q */
    for (i = 0; i < NQP; ++i) {
        ws->x_unc[i] = ws->q[i];
    }
    MPCG(chol_solve)(NQP, D.chol, ws->x_unc);
    for (i = 0; i < NQP; ++i) {
        ws->x_unc[i] = -ws->x_unc[i];
    }
    ws->iterations = 0;
    for (i = 0; i < NM; ++i) {
        ws->lam[i] = MPCG_C(0.0);
    }
#if MPCG_NM > 0
    {
        int all_ok = 1, iters = 0;
        /* K = hbar - G x_unc */
        MPCG(gemv)(NM, NQP, D.G, ws->x_unc, ws->tmp);
        for (i = 0; i < NM; ++i) {
            ws->K[i] = ws->h[i] - ws->tmp[i];
        }
        for (i = 0; i < NM; ++i) {
            if (D.zero_row[i] && isfinite(ws->h[i]) && ws->h[i] < -D.feas_tol) {
                for (i = 0; i < NQP; ++i) {
                    ws->sol[i] = ws->x_unc[i];
                }
                return verified(ws, MPCG_ST_PRIMAL_INFEASIBLE);
            }
        }
        ws->n_rows = 0;
        for (i = 0; i < NM; ++i) {
            if (isfinite(ws->h[i]) && !D.zero_row[i]) {
                ws->rows[ws->n_rows++] = i;
                if (!(ws->K[i] >= -D.feas_tol)) {
                    all_ok = 0;
                }
            }
        }
        if (ws->n_rows > 0 && !all_ok) {
            if (MPCG_WARM_START && ws->has_warm) {
                for (i = 0; i < NM; ++i) {
                    ws->lam[i] = (isfinite(ws->h[i]) && !D.zero_row[i]) ? ws->warm[i] : MPCG_C(0.0);
                }
            }
            status = sweeps(ws, &iters);
            ws->iterations = iters;
            if (!MPCG(all_finite)(NM, ws->lam)) {
                for (i = 0; i < NQP; ++i) {
                    ws->sol[i] = (mpcg_real)NAN;
                }
                return verified(ws, MPCG_ST_NUMERICAL_ERROR);
            }
            /* x = x_unc - P^-1 G^T lam */
            MPCG(gemv)(NQP, NM, D.PinvGt, ws->lam, ws->tmp2);
            for (i = 0; i < NQP; ++i) {
                ws->sol[i] = ws->x_unc[i] - ws->tmp2[i];
            }
            if (has_iterate(status)) {
                for (i = 0; i < NM; ++i) {
                    ws->warm[i] = ws->lam[i];
                }
                ws->has_warm = 1;
            }
            return verified(ws, status);
        }
    }
#endif
    for (i = 0; i < NQP; ++i) {
        ws->sol[i] = ws->x_unc[i];
    }
    return verified_known(ws, MPCG_ST_SOLVED, 1);
}
