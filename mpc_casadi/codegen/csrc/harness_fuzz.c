/* Fuzz driver (fixed source): random measurements and set-points, including NaN, +-inf, huge and
 * tiny values, into the generated step. Checks that every applied input stays inside the
 * amplitude and rate limits; prints counts. Usage: fuzz STEPS SEED [RESET_EVERY]. Exit 1 on a
 * violation. */
#include <float.h>
#include <stdio.h>
#include <stdlib.h>
#include "fuzz_rng.h"
#include "mpcg_config.h"

static MPCG(workspace) ws;

static mpcg_real fuzz_value(double nominal, double spread)
{
    double v, big = (sizeof(mpcg_real) == sizeof(float)) ? (double)FLT_MAX : DBL_MAX;
    if (fuzz_garbage(fuzz_uniform(), big, 0, &v)) {
        return (mpcg_real)v;
    }
    return (mpcg_real)(nominal + spread * (2.0 * fuzz_uniform() - 1.0));
}

static int outside(mpcg_real v, mpcg_real lo, mpcg_real hi, mpcg_real tol)
{
    return !(v >= lo - tol && v <= hi + tol);
}

int main(int argc, char** argv)
{
    long steps = argc > 1 ? atol(argv[1]) : 10000;
    long reset_every = argc > 3 ? atol(argv[3]) : 2000;
    long k, violations = 0, errors = 0, status_count[16] = {0}, source_count[3] = {0};
    int i;
    const double rel = (sizeof(mpcg_real) == sizeof(float)) ? 1e-5 : 1e-12;
    mpcg_real y[MPCG_NY], r[MPCG_NY], u[MPCG_NU], u_prev[MPCG_NU];
    fuzz_seed(argc > 2 ? argv[2] : 0);
    if (MPCG(init)(&ws) != MPCG_OK) {
        return 3;
    }
    for (i = 0; i < MPCG_NU; ++i) {
        u_prev[i] = ws.u[i];
    }
    for (k = 0; k < steps; ++k) {
        int rc;
        if (reset_every > 0 && k > 0 && k % reset_every == 0) {
            MPCG(reset)(&ws);
            for (i = 0; i < MPCG_NU; ++i) {
                u_prev[i] = ws.u[i];
            }
        }
        for (i = 0; i < MPCG_NY; ++i) {
            y[i] = fuzz_value(0.5, 2.0);
            r[i] = fuzz_value(0.5, 2.0);
        }
        rc = MPCG(step)(&ws, y, r, u);
        if (rc < 0) {
            errors++;
        }
        if (rc >= 0 && MPCG(source)(&ws) >= 0 && MPCG(source)(&ws) < 3) {
            source_count[MPCG(source)(&ws)]++;
        }
        if (MPCG(solver_status)(&ws) >= 0 && MPCG(solver_status)(&ws) < 16) {
            status_count[MPCG(solver_status)(&ws)]++;
        }
        for (i = 0; i < MPCG_NU; ++i) {
            mpcg_real tol = (mpcg_real)(rel * (1.0 + fabs((double)u[i])));
            mpcg_real du = u[i] - u_prev[i];
            if (!isfinite(u[i]) || outside(u[i], MPCG(data).u_min[i], MPCG(data).u_max[i], 0)
                || outside(du, MPCG(data).du_min[i], MPCG(data).du_max[i], tol)) {
                if (violations < 10) {
                    fprintf(stderr, "violation at step %ld input %d: u=%.17g du=%.17g\n", k, i,
                            (double)u[i], (double)du);
                }
                violations++;
            }
            u_prev[i] = u[i];
        }
    }
    printf("steps %ld\n", steps);
    printf("qp %ld\nshifted_plan %ld\nhold %ld\n", source_count[MPCG_SRC_QP],
           source_count[MPCG_SRC_SHIFTED], source_count[MPCG_SRC_HOLD]);
    printf("violations %ld\nerrors %ld\n", violations, errors);
    for (i = 0; i < 16; ++i) {
        if (status_count[i]) {
            printf("status_%d %ld\n", i, status_count[i]);
        }
    }
    return violations ? 1 : 0;
}
