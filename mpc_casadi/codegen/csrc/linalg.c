/* Small dense linear-algebra kernels of the generated MPC (fixed source, copied verbatim). */
#include "linalg.h"

void MPCG(gemv)(int rows, int cols, const mpcg_real* A, const mpcg_real* x, mpcg_real* y)
{
    int i, j;
    for (i = 0; i < rows; ++i) {
        mpcg_real s = MPCG_C(0.0);
        const mpcg_real* a = A + (long)i * cols;
        for (j = 0; j < cols; ++j) {
            s += a[j] * x[j];
        }
        y[i] = s;
    }
}

void MPCG(gemv_t)(int rows, int cols, const mpcg_real* A, const mpcg_real* x, mpcg_real* y)
{
    int i, j;
    for (j = 0; j < cols; ++j) {
        y[j] = MPCG_C(0.0);
    }
    for (i = 0; i < rows; ++i) {
        const mpcg_real* a = A + (long)i * cols;
        const mpcg_real xi = x[i];
        if (xi == MPCG_C(0.0)) {
            continue; /* adds exact zeros (A is finite): inactive multipliers cost nothing */
        }
        for (j = 0; j < cols; ++j) {
            y[j] += a[j] * xi;
        }
    }
}

void MPCG(chol_solve)(int n, const mpcg_real* L, mpcg_real* b)
{
    int i, j;
    /* forward: L z = b */
    for (i = 0; i < n; ++i) {
        mpcg_real s = b[i];
        for (j = 0; j < i; ++j) {
            s -= L[(long)i * n + j] * b[j];
        }
        b[i] = s / L[(long)i * n + i];
    }
    /* backward: L^T x = z */
    for (i = n - 1; i >= 0; --i) {
        mpcg_real s = b[i];
        for (j = i + 1; j < n; ++j) {
            s -= L[(long)j * n + i] * b[j];
        }
        b[i] = s / L[(long)i * n + i];
    }
}

int MPCG(all_finite)(int n, const mpcg_real* v)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}
