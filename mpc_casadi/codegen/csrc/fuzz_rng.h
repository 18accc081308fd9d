/* Random values of the fuzz drivers (fixed source, header only; included by harness_fuzz.c of
 * the linear step and nmpc_fuzz.c of the NMPC step): a xorshift64* generator, uniform draws and
 * the classes of garbage both drivers feed their step. Every function is used by both. */
#ifndef FUZZ_RNG_H
#define FUZZ_RNG_H

#include <float.h>
#include <math.h>
#include <stdlib.h>

static unsigned long long fuzz_rng_state;

/* the state from the driver's SEED argument (NULL: seed 0) */
static void fuzz_seed(const char* arg)
{
    fuzz_rng_state = arg ? strtoull(arg, 0, 10) * 0x9E3779B97F4A7C15ULL + 1ULL : 1ULL;
}

static unsigned long long fuzz_next_u64(void)
{
    /* xorshift64* */
    fuzz_rng_state ^= fuzz_rng_state >> 12;
    fuzz_rng_state ^= fuzz_rng_state << 25;
    fuzz_rng_state ^= fuzz_rng_state >> 27;
    return fuzz_rng_state * 2685821657736338717ULL;
}

/* uniform in [0, 1) with 53 random bits */
static double fuzz_uniform(void)
{
    return (double)(fuzz_next_u64() >> 11) * (1.0 / 9007199254740992.0);
}

static double fuzz_sign(void)
{
    return fuzz_uniform() < 0.5 ? -1.0 : 1.0;
}

/* The garbage class of p (a uniform draw, possibly scaled): NaN (p < 0.03), +inf (< 0.05),
 * -inf (< 0.07), +-big * U (< 0.09), U(-5e11, 5e11) (< 0.11), U(-5e-31, 5e-31) (< 0.13) and,
 * with subnormal set, +-DBL_MIN * U (< 0.15: subnormal or zero). Returns 1 and writes *v for a
 * garbage class, else 0 (the caller draws a nominal value). */
static int fuzz_garbage(double p, double big, int subnormal, double* v)
{
    if (p < 0.03) {
        *v = NAN;
    } else if (p < 0.05) {
        *v = HUGE_VAL;
    } else if (p < 0.07) {
        *v = -HUGE_VAL;
    } else if (p < 0.09) {
        double s = fuzz_sign();
        *v = s * big * fuzz_uniform();
    } else if (p < 0.11) {
        *v = (fuzz_uniform() - 0.5) * 1e12;
    } else if (p < 0.13) {
        *v = (fuzz_uniform() - 0.5) * 1e-30;
    } else if (subnormal && p < 0.15) {
        double s = fuzz_sign();
        *v = s * DBL_MIN * fuzz_uniform();
    } else {
        return 0;
    }
    return 1;
}

#endif
