/* Small dense linear-algebra kernels of the generated MPC (row-major, static sizes given by the caller).
 * Fixed source copied verbatim into every bundle; names are prefixed through MPCG() from mpcg_config.h. */
#ifndef MPCG_LINALG_H
#define MPCG_LINALG_H

#include "mpcg_config.h"

/* y = A x, A is rows x cols row-major. */
void MPCG(gemv)(int rows, int cols, const mpcg_real* A, const mpcg_real* x, mpcg_real* y);
/* y = A^T x, A is rows x cols row-major (y has cols entries). */
void MPCG(gemv_t)(int rows, int cols, const mpcg_real* A, const mpcg_real* x, mpcg_real* y);
/* Solve (L L^T) x = b in place, L lower triangular n x n row-major (upper part ignored). */
void MPCG(chol_solve)(int n, const mpcg_real* L, mpcg_real* b);
/* Return 1 when every entry is finite. */
int MPCG(all_finite)(int n, const mpcg_real* v);

#endif
