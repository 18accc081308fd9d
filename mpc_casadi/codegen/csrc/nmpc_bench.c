/* Timing harness of the NMPC step (fixed source): replays a measurement trace in a C loop.
 * Usage: nmpc_bench TRACE REPEATS. TRACE (whitespace-separated numbers): z0 (nz), u0 (nu),
 * Z0 ((N+1) nz), U0 (Nc nu), the step count K, then K rows of y (nmeas) and r (ny); a row of
 * y with a non-finite entry is passed as no measurement (y_ok = 0, the run time's screening).
 * Prints the applied inputs of the first pass, then the median and minimum CPU time per step
 * (clock_gettime(CLOCK_PROCESS_CPUTIME_ID)) over every step of every pass. */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "nmpc_config.h"
#include "nmpc_step.h"

static int cmp(const void* a, const void* b)
{
    double x = *(const double*)a, y = *(const double*)b;
    return (x > y) - (x < y);
}

static double cpu_now(void)
{
    struct timespec t;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

static int all_finite(const double* v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}

static int read_n(FILE* f, double* v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (fscanf(f, "%lf", &v[i]) != 1) {
            return 0;
        }
    }
    return 1;
}

int main(int argc, char** argv)
{
    static double z0[NMPC_NZ], u0[NMPC_NU], Z0[(NMPC_N + 1) * NMPC_NZ], U0[NMPC_NC * NMPC_NU];
    double *ys, *rs, *times, u[NMPC_NU], info[NMPC_INFO_SIZE];
    int K, R, k, p, j;
    FILE* f;
    if (argc < 3 || (f = fopen(argv[1], "r")) == NULL) {
        fprintf(stderr, "usage: nmpc_bench TRACE REPEATS\n");
        return 2;
    }
    R = atoi(argv[2]);
    if (!read_n(f, z0, NMPC_NZ) || !read_n(f, u0, NMPC_NU)
        || !read_n(f, Z0, (NMPC_N + 1) * NMPC_NZ) || !read_n(f, U0, NMPC_NC * NMPC_NU)
        || fscanf(f, "%d", &K) != 1 || K <= 0 || R <= 0) {
        fprintf(stderr, "bad trace\n");
        return 2;
    }
    ys = malloc(sizeof(double) * (size_t)K * NMPC_NMEAS); /* the harness only; the step is static */
    rs = malloc(sizeof(double) * (size_t)K * NMPC_NY);
    times = malloc(sizeof(double) * (size_t)K * (size_t)R);
    for (k = 0; k < K; ++k) {
        if (!read_n(f, ys + k * NMPC_NMEAS, NMPC_NMEAS) || !read_n(f, rs + k * NMPC_NY, NMPC_NY)) {
            fprintf(stderr, "bad trace row %d\n", k);
            return 2;
        }
    }
    fclose(f);
    for (p = 0; p < R; ++p) {
        nmpc_init(z0, u0, Z0, U0);
        for (k = 0; k < K; ++k) {
            double t0 = cpu_now();
            const double* y = ys + k * NMPC_NMEAS;
            nmpc_step(y, all_finite(y, NMPC_NMEAS), rs + k * NMPC_NY, 1, u, info);
            times[p * K + k] = cpu_now() - t0;
            if (p == 0) {
                for (j = 0; j < NMPC_NU; ++j) {
                    printf("%.17g%c", u[j], j + 1 < NMPC_NU ? ' ' : '\n');
                }
            }
        }
    }
    qsort(times, (size_t)K * (size_t)R, sizeof(double), cmp);
    printf("median_us %.3f\nmin_us %.3f\nsteps %d\n", 1e6 * times[(K * R) / 2], 1e6 * times[0],
           K * R);
    free(ys);
    free(rs);
    free(times);
    return 0;
}
