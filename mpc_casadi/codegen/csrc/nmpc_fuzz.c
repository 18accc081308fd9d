/* Garbage-input fuzz driver of the generated NMPC step (fixed source). Random measurements and
 * set-points (NaN, +-inf, up to +-DBL_MAX, +-5e11, tiny, subnormal, or around the initial
 * output; the garbage share 1.5 %, 5 % or 15 % per entry, drawn for each segment between
 * resets) go straight into nmpc_step, the screening flags set at random (mostly "valid", so the
 * garbage reaches the estimator and the QP: the C step must stay safe without the Python
 * screen). Checks every applied input: finite, inside the amplitude limits and within the rate
 * limits of the previous input. Prints counts.
 * Usage: nmpc_fuzz STEPS SEED [RESET_EVERY [Y_SPREAD]]: the non-garbage measurements are the
 * initial output +- Y_SPREAD (1 + |y0|) (default 0.1), the set-points +- (1 + |r0|).
 * Exit 1 on a violation. */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "fuzz_rng.h"
#include "nmpc_config.h"
#include "nmpc_init.h"
#include "nmpc_step.h"

/* garbage with probability 0.15 g (g: this segment's level), else nominal +- spread */
static double fuzz_value(double nominal, double spread, double g)
{
    double v;
    if (fuzz_garbage(fuzz_uniform() / g, DBL_MAX, 1, &v)) {
        return v;
    }
    return nominal + spread * (2.0 * fuzz_uniform() - 1.0);
}

int main(int argc, char** argv)
{
    long steps = argc > 1 ? atol(argv[1]) : 10000;
    long reset_every = argc > 3 ? atol(argv[3]) : 2000;
    double y_spread = argc > 4 ? atof(argv[4]) : 0.1;
    long k, violations = 0, bad_info = 0, source_count[3] = {0}, flag_count[14] = {0};
    long by_level[3][3] = {{0}}, level_steps[3] = {0};
    long accepted = 0, reseeds = 0, y_valid = 0, r_valid = 0;
    static const double levels[3] = {0.1, 1.0 / 3.0, 1.0};
    double g;
    int i, lv;
    double y[NMPC_NMEAS > 0 ? NMPC_NMEAS : 1], r[NMPC_NY], u[NMPC_NU], u_prev[NMPC_NU], info[NMPC_INFO_SIZE];
    fuzz_seed(argc > 2 ? argv[2] : 0);
    nmpc_init(nmpc_init_z, nmpc_init_u, nmpc_init_Z, nmpc_init_U);
    for (i = 0; i < NMPC_NU; ++i) {
        u_prev[i] = nmpc_init_u[i];
    }
    lv = (int)(fuzz_next_u64() % 3);
    g = levels[lv];
    for (k = 0; k < steps; ++k) {
        int y_ok = fuzz_uniform() < 0.9, solve = fuzz_uniform() < 0.95, src, flag;
        if (reset_every > 0 && k > 0 && k % reset_every == 0) {
            reseeds += (long)info[4];
            nmpc_init(nmpc_init_z, nmpc_init_u, nmpc_init_Z, nmpc_init_U);
            for (i = 0; i < NMPC_NU; ++i) {
                u_prev[i] = nmpc_init_u[i];
            }
            lv = (int)(fuzz_next_u64() % 3);
            g = levels[lv];
        }
        for (i = 0; i < NMPC_NMEAS; ++i) {
            y[i] = fuzz_value(nmpc_init_y[i], y_spread * (1.0 + fabs(nmpc_init_y[i])), g);
        }
        for (i = 0; i < NMPC_NY; ++i) {
            r[i] = fuzz_value(nmpc_init_r[i], 1.0 + fabs(nmpc_init_r[i]), g);
        }
        y_valid += y_ok;
        r_valid += solve;
        nmpc_step(y, y_ok, r, solve, u, info);
        src = (int)info[0];
        flag = (int)info[1];
        level_steps[lv]++;
        if (src < 0 || src > 2 || flag < -8 || flag > 5 || !(info[2] >= 0.0)) {
            if (bad_info < 10) {
                fprintf(stderr, "bad info at step %ld: source %g flag %g iterations %g\n", k,
                        info[0], info[1], info[2]);
            }
            bad_info++;
        } else {
            source_count[src]++;
            flag_count[flag + 8]++;
            by_level[lv][src]++;
        }
        accepted += info[5] != 0.0;
        for (i = 0; i < NMPC_NU; ++i) {
            double du = u[i] - u_prev[i];
            double tol = 1e-12 * (1.0 + fabs(u[i]));
            if (!isfinite(u[i]) || !(u[i] >= nmpc_u_min[i] && u[i] <= nmpc_u_max[i])
                || !(du >= nmpc_du_min[i] - tol && du <= nmpc_du_max[i] + tol)) {
                if (violations < 10) {
                    fprintf(stderr, "violation at step %ld input %d: u=%.17g du=%.17g\n", k, i,
                            u[i], du);
                }
                violations++;
            }
            u_prev[i] = u[i];
        }
    }
    reseeds += steps > 0 ? (long)info[4] : 0;
    printf("steps %ld\n", steps);
    printf("qp %ld\nshifted_plan %ld\nhold %ld\n", source_count[NMPC_SRC_QP],
           source_count[NMPC_SRC_SHIFTED], source_count[NMPC_SRC_HOLD]);
    printf("violations %ld\nbad_info %ld\naccepted %ld\nreseeds %ld\n", violations, bad_info,
           accepted, reseeds);
    printf("y_valid_flag %ld\nr_valid_flag %ld\n", y_valid, r_valid);
    for (i = 0; i < 14; ++i) {
        if (flag_count[i]) {
            printf("flag_%d %ld\n", i - 8, flag_count[i]);
        }
    }
    for (i = 0; i < 3; ++i) {
        printf("level%d_steps %ld\nlevel%d_qp %ld\nlevel%d_shifted_plan %ld\nlevel%d_hold %ld\n",
               i, level_steps[i], i, by_level[i][0], i, by_level[i][1], i, by_level[i][2]);
    }
    return violations || bad_info ? 1 : 0;
}
