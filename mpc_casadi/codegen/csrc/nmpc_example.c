/* Example of the generated NMPC step (fixed source): starts from the compiled-from state
 * (nmpc_init.h) and runs STEPS steps at a constant measurement (the model's output at the
 * initial estimate) and the set-point R (default: that output, i.e. hold).
 * Usage: nmpc_example [STEPS [R1 ... RNY]]. Prints one line per step: source, DAQP exit flag,
 * iterations, accepted, applied input. Exit 1 when an input is not finite. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>

#include "nmpc_config.h"
#include "nmpc_init.h"
#include "nmpc_step.h"

int main(int argc, char** argv)
{
    double y[NMPC_NMEAS > 0 ? NMPC_NMEAS : 1], r[NMPC_NY], u[NMPC_NU], info[NMPC_INFO_SIZE];
    long steps = argc > 1 ? atol(argv[1]) : 10, k;
    int i, bad = 0;
    for (i = 0; i < NMPC_NMEAS; ++i) {
        y[i] = nmpc_init_y[i];
    }
    for (i = 0; i < NMPC_NY; ++i) {
        r[i] = argc > 2 + i ? atof(argv[2 + i]) : nmpc_init_r[i];
    }
    nmpc_init(nmpc_init_z, nmpc_init_u, nmpc_init_Z, nmpc_init_U);
    for (k = 0; k < steps; ++k) {
        nmpc_step(y, 1, r, 1, u, info);
        printf("step %ld source %d flag %d iterations %d accepted %d u", k, (int)info[0],
               (int)info[1], (int)info[2], (int)info[5]);
        for (i = 0; i < NMPC_NU; ++i) {
            printf(" %.17g", u[i]);
            bad |= !isfinite(u[i]);
        }
        printf("\n");
    }
    return bad;
}
