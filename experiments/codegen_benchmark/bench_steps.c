/* Per-step host timing: reads a trace (harness_trace.c format), replays it REPEAT times (reset
 * before each pass) and prints, per step, the smallest wall time over the passes in ns, measured
 * inside C with clock_gettime(CLOCK_MONOTONIC), then one line per step "k ns iterations".
 * Usage: bench_steps REPEAT < trace. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "mpcg_config.h"

#define MAX_STEPS 20000

static MPCG(workspace) ws;
static mpcg_real ys[MAX_STEPS * MPCG_NY];
static mpcg_real rs[MAX_STEPS * MPCG_NY];
static double best[MAX_STEPS];
static int iters[MAX_STEPS];

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

int main(int argc, char** argv)
{
    long steps, k, rep, repeat = argc > 1 ? atol(argv[1]) : 20;
    int ny;
    double checksum = 0.0;
    mpcg_real u[MPCG_NU];
    if (scanf("%ld %d", &steps, &ny) != 2 || ny != MPCG_NY || steps < 1 || steps > MAX_STEPS) {
        return 2;
    }
    for (k = 0; k < steps * 2 * MPCG_NY; ++k) {
        double v;
        long s = k / (2 * MPCG_NY), j = k % (2 * MPCG_NY);
        if (scanf("%lf", &v) != 1) {
            return 2;
        }
        if (j < MPCG_NY) {
            ys[s * MPCG_NY + j] = (mpcg_real)v;
        } else {
            rs[s * MPCG_NY + j - MPCG_NY] = (mpcg_real)v;
        }
    }
    for (k = 0; k < steps; ++k) {
        best[k] = 1e300;
    }
    MPCG(init)(&ws);
    for (rep = 0; rep < repeat; ++rep) {
        MPCG(reset)(&ws);
        for (k = 0; k < steps; ++k) {
            double t0 = now_ns(), dt;
            MPCG(step)(&ws, ys + k * MPCG_NY, rs + k * MPCG_NY, u);
            dt = now_ns() - t0;
            if (dt < best[k]) {
                best[k] = dt;
            }
            iters[k] = MPCG(iterations)(&ws);
            checksum += (double)u[0];
        }
    }
    printf("steps %ld repeat %ld checksum %.17g\n", steps, repeat, checksum);
    for (k = 0; k < steps; ++k) {
        printf("%ld %.1f %d\n", k, best[k], iters[k]);
    }
    return 0;
}
