/* The NMPC real-time-iteration step in C (fixed source; dimensions and nmpc_real in
 * nmpc_config.h, which is included first). */
#ifndef NMPC_STEP_H
#define NMPC_STEP_H

/* step sources (FallbackLadder): 0 "qp", 1 "shifted_plan", 2 "hold" */
#define NMPC_SRC_QP 0
#define NMPC_SRC_SHIFTED 1
#define NMPC_SRC_HOLD 2

/* innovation gate verdicts (shell.gate): 0 pass (or no gate / no measurement), 1 rejected,
 * 2 re-acquired, 3 not yet initialised: the sample waits for init_samples agreeing ones
 * (InnovationGate.initial; no measurement, no solve) */
#define NMPC_GATE_PASS 0
#define NMPC_GATE_REJECT 1
#define NMPC_GATE_REACQUIRE 2
#define NMPC_GATE_WAIT 3

/* the trajectory guess the step's QP was built on (NMPCController._guess_candidates, in its
 * order, then the feedback phase's build at the corrected estimate when none was built): -1
 * none, 0 shifted, 1 and 2 shortened 1/2 and 1/4 of the way from the last finite linearisation
 * point (the anchor), 3 simulated hold, 4 constant, 5 the anchor itself, 6 at the estimate */
#define NMPC_GUESS_NONE (-1)
#define NMPC_GUESS_SHIFTED 0
#define NMPC_GUESS_HALF 1
#define NMPC_GUESS_QUARTER 2
#define NMPC_GUESS_HOLD 3
#define NMPC_GUESS_CONSTANT 4
#define NMPC_GUESS_ANCHOR 5
#define NMPC_GUESS_ESTIMATE 6

/* entries of the double info array of nmpc_step */
#define NMPC_INFO_SIZE 9

/* What one step did. */
typedef struct {
    int source;     /* NMPC_SRC_* */
    int exitflag;   /* DAQP's exit flag (0: no solve) */
    int iterations; /* DAQP's iterations */
    int reseeds;    /* re-seeds of the trajectory guess so far */
    int accepted;   /* the QP answer was accepted */
    int gate;       /* NMPC_GATE_* */
    int guess;      /* NMPC_GUESS_* */
    int initialized; /* the estimator is initialised (init_samples agreeing samples seen) */
    nmpc_real primal; /* primal residual of the answer (NaN: none) */
} nmpc_info;

/* Start from the state estimate z0 (NMPC_NZ), the input u0 (NMPC_NU) and the trajectory guess
 * Z0 ((N+1) x nz, node-major), U0 (Nc x nu); the covariance is the EKF's P0. */
void nmpc_init_real(const nmpc_real* z0, const nmpc_real* u0, const nmpc_real* Z0,
                    const nmpc_real* U0);

/* One step: y (NMPC_NMEAS entries; y_ok = 0: no valid measurement), the set-point r (NMPC_NY;
 * solve = 0: no solve this step). Writes the applied input u (NMPC_NU) and *info. Returns 0. */
int nmpc_step_real(const nmpc_real* y, int y_ok, const nmpc_real* r, int solve, nmpc_real* u,
                   nmpc_info* info);

/* The estimate used by the last step (NMPC_NZ) and the trajectory guess (nodes, moves). */
void nmpc_state_real(nmpc_real* z_hat, nmpc_real* Z, nmpc_real* U);

/* The same in double whatever nmpc_real is (converted at the boundary); info[NMPC_INFO_SIZE]:
 * source, DAQP exit flag, iterations, primal residual, reseeds so far, accepted, gate, guess,
 * initialized. */
void nmpc_init(const double* z0, const double* u0, const double* Z0, const double* U0);
int nmpc_step(const double* y, int y_ok, const double* r, int solve, double* u, double* info);
void nmpc_state(double* z_hat, double* Z, double* U);

#endif
