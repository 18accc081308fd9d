/* Target trace replay (fixed source): runs the trace embedded as <prefix>_trace.c and prints
 * "U k rc status iterations source u..." per step through semihosting; returns 0. */
#include <stdio.h>
#include "mpcg_config.h"

extern const int MPCG(trace_steps);
extern const mpcg_real* const MPCG(trace_y);
extern const mpcg_real* const MPCG(trace_r);

static MPCG(workspace) ws;

int main(void)
{
    int k, i;
    mpcg_real u[MPCG_NU];
    if (MPCG(init)(&ws) != MPCG_OK) {
        return 3;
    }
    printf("BEGIN %d\n", MPCG(trace_steps));
    for (k = 0; k < MPCG(trace_steps); ++k) {
        int rc = MPCG(step)(&ws, MPCG(trace_y) + (long)k * MPCG_NY,
                            MPCG(trace_r) + (long)k * MPCG_NY, u);
        printf("U %d %d %d %d %d", k, rc, MPCG(solver_status)(&ws), MPCG(iterations)(&ws),
               MPCG(source)(&ws));
        for (i = 0; i < MPCG_NU; ++i) {
            printf(" %.17g", (double)u[i]);
        }
        printf("\n");
    }
    printf("END\n");
    return 0;
}
