/* Cortex-M4 (QEMU mps2-an386) replay of the NMPC step (fixed source): runs the trace embedded
 * as nmpc_trace.c through nmpc_step_real (a row of y with a non-finite entry is no measurement,
 * y_ok = 0, as the run time's screening) and prints through semihosting, per step,
 * "U k source gate exitflag iterations ticks u..." (ticks: SysTick counts, processor clock, around
 * the one nmpc_step_real call), then "STACK bytes" (the deepest stack use of the step calls: the
 * stack below main's frame is painted before each step and scanned right after it) and "END".
 * Returns 0. */
#include <math.h>
#include <stdio.h>

#include "nmpc_config.h"
#include "nmpc_step.h"

extern const int nmpc_trace_steps;
extern const nmpc_real nmpc_trace_z0[], nmpc_trace_u0[], nmpc_trace_Z0[], nmpc_trace_U0[];
extern const nmpc_real nmpc_trace_y[], nmpc_trace_r[];

#define SYST_CSR (*(volatile unsigned long*)0xE000E010UL)
#define SYST_RVR (*(volatile unsigned long*)0xE000E014UL)
#define SYST_CVR (*(volatile unsigned long*)0xE000E018UL)
#define SYST_MASK 0xFFFFFFUL /* 24-bit down-counter */
#define PAINT 0xC5C5C5C5UL
#define PAINT_WORDS 4096 /* 16 KiB of stack checked */

static volatile unsigned long* paint_base;

/* paint the stack from 256 bytes below the current stack pointer down (noinline: called from
 * main, so the step's frames start above the painted words) */
static __attribute__((noinline)) void paint(void)
{
    unsigned long sp;
    volatile unsigned long* p;
    int i;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    p = (volatile unsigned long*)(sp - 64 * sizeof(unsigned long));
    paint_base = p;
    for (i = 0; i < PAINT_WORDS; ++i) {
        p[-i] = PAINT;
    }
}

static unsigned long stack_used(void)
{
    int i = PAINT_WORDS - 1;
    while (i > 0 && paint_base[-i] == PAINT) {
        --i;
    }
    return (unsigned long)(i + 64) * sizeof(unsigned long);
}

static int all_finite(const nmpc_real* v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}

int main(void)
{
    static nmpc_real u[NMPC_NU];
    nmpc_info info;
    unsigned long deepest = 0;
    int k, j;
    SYST_RVR = SYST_MASK;
    SYST_CVR = 0;
    SYST_CSR = 5; /* enable, processor clock, no interrupt */
    nmpc_init_real(nmpc_trace_z0, nmpc_trace_u0, nmpc_trace_Z0, nmpc_trace_U0);
    printf("BEGIN %d %d\n", nmpc_trace_steps, (int)sizeof(nmpc_real));
    for (k = 0; k < nmpc_trace_steps; ++k) {
        unsigned long t0, t1, used;
        const nmpc_real* y = nmpc_trace_y + (long)k * NMPC_NMEAS;
        int y_ok = all_finite(y, NMPC_NMEAS);
        paint();
        t0 = SYST_CVR;
        nmpc_step_real(y, y_ok, nmpc_trace_r + (long)k * NMPC_NY, 1, u, &info);
        t1 = SYST_CVR;
        used = stack_used();
        deepest = used > deepest ? used : deepest;
        printf("U %d %d %d %d %d %lu", k, info.source, info.gate, info.exitflag, info.iterations,
               (t0 - t1) & SYST_MASK);
        for (j = 0; j < NMPC_NU; ++j) {
            printf(" %.17g", (double)u[j]);
        }
        printf("\n");
    }
    printf("STACK %lu\nEND\n", deepest);
    return 0;
}
