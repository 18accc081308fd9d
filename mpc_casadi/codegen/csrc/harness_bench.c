/* Host timing (fixed source): reads a trace like harness_trace.c, then replays it REPEAT times
 * (reset before each pass) and prints the mean and best wall time per step measured inside C with
 * clock_gettime(CLOCK_MONOTONIC). Usage: bench REPEAT < trace. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "mpcg_config.h"

#define MAX_STEPS 100000

static MPCG(workspace) ws;
static mpcg_real ys[MAX_STEPS * MPCG_NY];
static mpcg_real rs[MAX_STEPS * MPCG_NY];

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

int main(int argc, char** argv)
{
    long steps, k, rep, repeat = argc > 1 ? atol(argv[1]) : 20;
    int ny, i;
    double best = 1e300, total = 0.0, checksum = 0.0;
    mpcg_real u[MPCG_NU];
    if (scanf("%ld %d", &steps, &ny) != 2 || ny != MPCG_NY || steps < 1 || steps > MAX_STEPS) {
        return 2;
    }
    for (k = 0; k < steps * 2 * MPCG_NY; ++k) {
        double v;
        if (scanf("%lf", &v) != 1) {
            return 2;
        }
        if ((k % (2 * MPCG_NY)) < MPCG_NY) {
            ys[(k / (2 * MPCG_NY)) * MPCG_NY + k % (2 * MPCG_NY)] = (mpcg_real)v;
        } else {
            rs[(k / (2 * MPCG_NY)) * MPCG_NY + k % (2 * MPCG_NY) - MPCG_NY] = (mpcg_real)v;
        }
    }
    MPCG(init)(&ws);
    for (rep = 0; rep < repeat; ++rep) {
        double t0, dt;
        MPCG(reset)(&ws);
        t0 = now_ns();
        for (k = 0; k < steps; ++k) {
            MPCG(step)(&ws, ys + k * MPCG_NY, rs + k * MPCG_NY, u);
            checksum += (double)u[0];
        }
        dt = (now_ns() - t0) / (double)steps;
        total += dt;
        if (dt < best) {
            best = dt;
        }
    }
    for (i = 0; i < MPCG_NU; ++i) {
        checksum += (double)u[i];
    }
    printf("steps %ld repeat %ld mean_ns %.1f best_ns %.1f checksum %.6g\n", steps, repeat,
           total / (double)repeat, best, checksum);
    return 0;
}
