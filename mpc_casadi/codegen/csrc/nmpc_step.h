/* The NMPC real-time-iteration step in C (fixed source; dimensions in nmpc_config.h). */
#ifndef NMPC_STEP_H
#define NMPC_STEP_H

/* step sources (FallbackLadder): 0 "qp", 1 "shifted_plan", 2 "hold" */
#define NMPC_SRC_QP 0
#define NMPC_SRC_SHIFTED 1
#define NMPC_SRC_HOLD 2

/* Start from the state estimate z0 (NMPC_NZ), the input u0 (NMPC_NU), the covariance P0 (the
 * EKF's, column-major) and the trajectory guess Z0 ((N+1) x nz, node-major), U0 (Nc x nu). */
void nmpc_init(const double* z0, const double* u0, const double* Z0, const double* U0);

/* One step: y (NMPC_NMEAS entries; y_ok = 0: no valid measurement), the set-point r (NMPC_NY;
 * solve = 0: no solve this step). Writes the applied input u (NMPC_NU) and info[6]: source,
 * DAQP exit flag (0: no solve), DAQP iterations, primal residual, reseeds so far, accepted.
 * Returns 0. */
int nmpc_step(const double* y, int y_ok, const double* r, int solve, double* u, double* info);

/* The estimate used by the last step (NMPC_NZ) and the trajectory guess (nodes, moves). */
void nmpc_state(double* z_hat, double* Z, double* U);

#endif
