/* Hildreth's QP procedure (Wang 2009, sec. 2.4) mirrored from mpc_casadi.qp.solvers.hildreth (fixed source). */
#ifndef MPCG_HILDRETH_H
#define MPCG_HILDRETH_H

#include "mpcg_config.h"

/* Solve min 1/2 x'Px + q'x s.t. G x <= h for ws->q and ws->h with the exported G, P, chol(P),
 * P^-1 G', H = G P^-1 G'. Writes ws->sol (NQP), ws->lam (NM), ws->iterations and
 * the residuals (qp_verify.h), updates the warm start and returns the (verified) status code,
 * exactly as HildrethBackend.solve() does (including the toolkit's five-test check). */
int MPCG(hildreth_solve)(MPCG(workspace)* ws);

/* Forget the warm start (QPBackend.reset_warm_start). */
void MPCG(hildreth_reset_warm)(MPCG(workspace)* ws);

#endif
