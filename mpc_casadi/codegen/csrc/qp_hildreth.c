/* QP glue of the "hildreth" variant: q = Fq x - Rq r (+ q0) (+ Fqd dd),
 * h = gamma0 + Gamma u_prev (+ Gx x) (+ Gd dd), Hildreth solve. q0 and Gx exist with output
 * constraints (MPCG_HAS_Q0, MPCG_HAS_GX); Fqd and Gd with a measured disturbance. */
#include "mpcg_config.h"
#include "linalg.h"
#include "hildreth.h"

#define D (MPCG(data))

int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev);
void MPCG(qp_reset_warm)(MPCG(workspace)* ws);
void MPCG(qp_init)(MPCG(workspace)* ws);

int MPCG(qp_solve)(MPCG(workspace)* ws, const mpcg_real* x_hat, const mpcg_real* r,
                   const mpcg_real* u_prev)
{
    int i;
    /* CondensedFormulation.vectors */
    MPCG(gemv)(MPCG_NQP, MPCG_NX, D.Fq, x_hat, ws->q);
    MPCG(gemv)(MPCG_NQP, MPCG_NY, D.Rq, r, ws->tmp2);
    for (i = 0; i < MPCG_NQP; ++i) {
        ws->q[i] = ws->q[i] - ws->tmp2[i];
    }
#if MPCG_HAS_Q0
    for (i = 0; i < MPCG_NQP; ++i) {
        ws->q[i] = ws->q[i] + D.q0[i];
    }
#endif
#if MPCG_NDIST > 0
    /* the measured disturbance's move fed forward: q += Fqd dd */
    if (ws->has_dd) {
        MPCG(gemv)(MPCG_NQP, MPCG_NDIST, D.Fqd, ws->dd, ws->tmp2);
        for (i = 0; i < MPCG_NQP; ++i) {
            ws->q[i] = ws->q[i] + ws->tmp2[i];
        }
    }
#endif
#if MPCG_NM > 0
    /* CondensedConstraints.gamma */
    MPCG(gemv)(MPCG_NM, MPCG_NU, D.Gamma, u_prev, ws->tmp);
    for (i = 0; i < MPCG_NM; ++i) {
        ws->h[i] = D.gamma0[i] + ws->tmp[i];
    }
#if MPCG_HAS_GX
    MPCG(gemv)(MPCG_NM, MPCG_NX, D.Gx, x_hat, ws->tmp);
    for (i = 0; i < MPCG_NM; ++i) {
        ws->h[i] = ws->h[i] + ws->tmp[i];
    }
#endif
#if MPCG_HAS_GD
    /* h += Gd dd (output rows see the disturbance prediction) */
    if (ws->has_dd) {
        MPCG(gemv)(MPCG_NM, MPCG_NDIST, D.Gd, ws->dd, ws->tmp);
        for (i = 0; i < MPCG_NM; ++i) {
            ws->h[i] = ws->h[i] + ws->tmp[i];
        }
    }
#endif
#else
    (void)u_prev;
#endif
    return MPCG(hildreth_solve)(ws);
}

void MPCG(qp_reset_warm)(MPCG(workspace)* ws)
{
    MPCG(hildreth_reset_warm)(ws);
}

void MPCG(qp_init)(MPCG(workspace)* ws)
{
    int i;
    for (i = 0; i < MPCG_NM_ALLOC; ++i) {
        ws->h[i] = MPCG_C(0.0);
        ws->warm[i] = MPCG_C(0.0);
        ws->lam[i] = MPCG_C(0.0);
    }
}
