/* Host trace replay (fixed source): reads "steps ny" then one line "y... r..." per step from stdin,
 * runs the generated step and prints "U k rc status iterations source u..." per step. */
#include <stdio.h>
#include <stdlib.h>
#include "mpcg_config.h"

static MPCG(workspace) ws;

int main(void)
{
    long steps, k;
    int ny, i;
    mpcg_real y[MPCG_NY], r[MPCG_NY], u[MPCG_NU];
    if (scanf("%ld %d", &steps, &ny) != 2 || ny != MPCG_NY || steps < 0) {
        fprintf(stderr, "bad trace header\n");
        return 2;
    }
    if (MPCG(init)(&ws) != MPCG_OK) {
        return 3;
    }
    for (k = 0; k < steps; ++k) {
        int rc;
        char buf[64];
        for (i = 0; i < 2 * MPCG_NY; ++i) {
            double v;
            if (scanf("%63s", buf) != 1) {
                fprintf(stderr, "short trace at step %ld\n", k);
                return 2;
            }
            v = strtod(buf, 0);
            if (i < MPCG_NY) {
                y[i] = (mpcg_real)v;
            } else {
                r[i - MPCG_NY] = (mpcg_real)v;
            }
        }
        rc = MPCG(step)(&ws, y, r, u);
        printf("U %ld %d %d %d %d", k, rc, MPCG(solver_status)(&ws), MPCG(iterations)(&ws),
               MPCG(source)(&ws));
        for (i = 0; i < MPCG_NU; ++i) {
            printf(" %.17g", (double)u[i]);
        }
        printf("\n");
    }
    return 0;
}
