/* The toolkit's check of a QP answer (QPProblem.residuals, VerifySettings.failures), fixed source. */
#ifndef MPCG_QP_VERIFY_H
#define MPCG_QP_VERIFY_H

#include "mpcg_config.h"

/* QPProblem.residuals of min 1/2 x'Px + q'x s.t. G x <= ws->h (m rows, n variables) at x with
 * the multipliers z (same quantities in the same order): writes ws->primal_residual,
 * dual_residual, duality_gap, complementarity, sign_violation and the scales primal_scale,
 * dual_scale, gap_scale. A non-finite x gives infinite residuals and zero scales.
 * tn (n entries) and tnm (max(n, m) entries) are scratch buffers. */
void MPCG(qp_residuals)(MPCG(workspace)* ws, int n, int m, const mpcg_real* P,
                        const mpcg_real* G, const mpcg_real* q, const mpcg_real* x,
                        const mpcg_real* z, mpcg_real* tn, mpcg_real* tnm);

/* VerifySettings.failures (rule "full") on the residuals in ws: 1 when all five tests pass,
 * the primal and dual scales capped at 1 + ||h||_inf (finite entries) and 1 + ||q||_inf. */
int MPCG(qp_passes)(const MPCG(workspace)* ws, int n, int m, const mpcg_real* q,
                    mpcg_real eps_abs, mpcg_real eps_rel, mpcg_real eps_gap_rel, int check_dual);

#endif
