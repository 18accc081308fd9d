"""HPIPM called directly (the library CasADi ships), with a workspace kept between solves."""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.c_kernel import cache_dir

#: A small C layer over HPIPM's OCP QP interface: ``hp_create`` builds the dimensions, the QP,
#: the solution, the arguments and the IPM workspace once (one allocation); ``hp_solve`` sets
#: every stage's data from one staging array (dense column-major blocks at offsets chosen by
#: the caller), solves, and writes the primal solution, the dynamics multipliers and the bound
#: multipliers (upper minus lower) into flat arrays.
SOURCE = r"""
#define _POSIX_C_SOURCE 199309L
#include <time.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#include "hpipm_d_ocp_qp_dim.h"
#include "hpipm_d_ocp_qp.h"
#include "hpipm_d_ocp_qp_sol.h"
#include "hpipm_d_ocp_qp_ipm.h"
#include "hpipm_d_part_cond.h"

#define NOFF 16

typedef struct {
    int N;
    int *nx, *nu, *nbx, *nbu, *ng, *ns;
    int *idxbx, *idxbu;           /* flat, per stage */
    long *off;                    /* NOFF offsets per stage into the staging array */
    double **p;                   /* pointer tables: 16 per stage */
    int **hidxbx, **hidxbu, **hidxs, **hidxs_rev;
    double **hnull;
    struct d_ocp_qp_dim dim;
    struct d_ocp_qp qp;
    struct d_ocp_qp_sol sol;
    struct d_ocp_qp_ipm_arg arg;
    struct d_ocp_qp_ipm_ws ws;
    void *mem_dim, *mem_qp, *mem_sol, *mem_arg, *mem_ws;
    /* partial condensing (N2 > 0): the condensed QP and its own IPM */
    int N2;
    int *block;
    struct d_ocp_qp_dim dim2;
    struct d_ocp_qp qp2;
    struct d_ocp_qp_sol sol2;
    struct d_ocp_qp_ipm_arg arg2;
    struct d_ocp_qp_ipm_ws ws2;
    struct d_part_cond_qp_arg pc_arg;
    struct d_part_cond_qp_ws pc_ws;
    void *mem2[7];
} hp_t;

void hp_free(void *h) {
    hp_t *s = (hp_t *) h;
    if (!s) return;
    free(s->mem_dim); free(s->mem_qp); free(s->mem_sol); free(s->mem_arg); free(s->mem_ws);
    { int i; for (i = 0; i < 7; ++i) free(s->mem2[i]); }
    free(s->block);
    free(s->nx); free(s->idxbx); free(s->idxbu); free(s->off); free(s->p);
    free(s->hidxbx); free(s->hidxbu); free(s->hidxs); free(s->hidxs_rev); free(s->hnull);
    free(s);
}

/* off per stage: A B b Q S R q r lbx ubx lbu ubu lbx_mask ubx_mask lbu_mask ubu_mask */
void *hp_create(int N, const int *nx, const int *nu, const int *nbx, const int *nbu,
                const int *idxbx, const int *idxbu, const long *off, int mode, int iter_max,
                double tol_stat, double tol_eq, double tol_ineq, double tol_comp, int N2,
                const int *blocks) {
    int k, i, nbx_t = 0, nbu_t = 0;
    hp_t *s = (hp_t *) calloc(1, sizeof(hp_t));
    if (!s) return NULL;
    s->N = N;
    s->nx = (int *) calloc(6 * (N + 1), sizeof(int));
    s->nu = s->nx + (N + 1); s->nbx = s->nu + (N + 1); s->nbu = s->nbx + (N + 1);
    s->ng = s->nbu + (N + 1); s->ns = s->ng + (N + 1);
    for (k = 0; k <= N; ++k) {
        s->nx[k] = nx[k]; s->nu[k] = nu[k]; s->nbx[k] = nbx[k]; s->nbu[k] = nbu[k];
        nbx_t += nbx[k]; nbu_t += nbu[k];
    }
    s->idxbx = (int *) calloc(nbx_t + 1, sizeof(int));
    s->idxbu = (int *) calloc(nbu_t + 1, sizeof(int));
    memcpy(s->idxbx, idxbx, nbx_t * sizeof(int));
    memcpy(s->idxbu, idxbu, nbu_t * sizeof(int));
    s->off = (long *) malloc(NOFF * (N + 1) * sizeof(long));
    memcpy(s->off, off, NOFF * (N + 1) * sizeof(long));
    s->p = (double **) calloc(NOFF * (N + 1), sizeof(double *));
    s->hidxbx = (int **) calloc(N + 1, sizeof(int *));
    s->hidxbu = (int **) calloc(N + 1, sizeof(int *));
    s->hidxs = (int **) calloc(N + 1, sizeof(int *));
    s->hidxs_rev = (int **) calloc(N + 1, sizeof(int *));
    s->hnull = (double **) calloc(N + 1, sizeof(double *));
    if (!s->nx || !s->idxbx || !s->idxbu || !s->off || !s->p || !s->hidxbx || !s->hidxbu
        || !s->hidxs || !s->hidxs_rev || !s->hnull) { hp_free(s); return NULL; }
    {
        int ox = 0, ou = 0;
        for (k = 0; k <= N; ++k) {
            s->hidxbx[k] = s->idxbx + ox; ox += nbx[k];
            s->hidxbu[k] = s->idxbu + ou; ou += nbu[k];
        }
    }
    s->mem_dim = malloc(d_ocp_qp_dim_memsize(N));
    if (!s->mem_dim) { hp_free(s); return NULL; }
    d_ocp_qp_dim_create(N, &s->dim, s->mem_dim);
    d_ocp_qp_dim_set_all(s->nx, s->nu, s->nbx, s->nbu, s->ng, s->ns, &s->dim);
    s->mem_qp = malloc(d_ocp_qp_memsize(&s->dim));
    s->mem_sol = malloc(d_ocp_qp_sol_memsize(&s->dim));
    s->mem_arg = malloc(d_ocp_qp_ipm_arg_memsize(&s->dim));
    if (!s->mem_qp || !s->mem_sol || !s->mem_arg) { hp_free(s); return NULL; }
    d_ocp_qp_create(&s->dim, &s->qp, s->mem_qp);
    d_ocp_qp_sol_create(&s->dim, &s->sol, s->mem_sol);
    d_ocp_qp_ipm_arg_create(&s->dim, &s->arg, s->mem_arg);
    d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) mode, &s->arg);
    d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_stat(&tol_stat, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_eq(&tol_eq, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_ineq(&tol_ineq, &s->arg);
    d_ocp_qp_ipm_arg_set_tol_comp(&tol_comp, &s->arg);
    s->mem_ws = malloc(d_ocp_qp_ipm_ws_memsize(&s->dim, &s->arg));
    if (!s->mem_ws) { hp_free(s); return NULL; }
    d_ocp_qp_ipm_ws_create(&s->dim, &s->arg, &s->ws, s->mem_ws);
    s->N2 = (N2 > 0 && N2 < N) ? N2 : 0;
    if (s->N2) {
        void **m2 = s->mem2;
        s->block = (int *) calloc(s->N2 + 1, sizeof(int));
        m2[0] = malloc(d_ocp_qp_dim_memsize(s->N2));
        if (!s->block || !m2[0]) { hp_free(s); return NULL; }
        if (blocks) {
            for (k = 0; k < s->N2; ++k) s->block[k] = blocks[k];
            s->block[s->N2] = 0;
        } else {
            d_part_cond_qp_compute_block_size(N, s->N2, s->block);
        }
        d_ocp_qp_dim_create(s->N2, &s->dim2, m2[0]);
        d_part_cond_qp_compute_dim(&s->dim, s->block, &s->dim2);
        m2[1] = malloc(d_part_cond_qp_arg_memsize(s->N2));
        if (!m2[1]) { hp_free(s); return NULL; }
        d_part_cond_qp_arg_create(s->N2, &s->pc_arg, m2[1]);
        d_part_cond_qp_arg_set_default(&s->pc_arg);
        d_part_cond_qp_arg_set_comp_prim_sol(1, &s->pc_arg);
        d_part_cond_qp_arg_set_comp_dual_sol_eq(1, &s->pc_arg);
        d_part_cond_qp_arg_set_comp_dual_sol_ineq(1, &s->pc_arg);
        m2[2] = malloc(d_part_cond_qp_ws_memsize(&s->dim, s->block, &s->dim2, &s->pc_arg));
        m2[3] = malloc(d_ocp_qp_memsize(&s->dim2));
        m2[4] = malloc(d_ocp_qp_sol_memsize(&s->dim2));
        m2[5] = malloc(d_ocp_qp_ipm_arg_memsize(&s->dim2));
        if (!m2[2] || !m2[3] || !m2[4] || !m2[5]) { hp_free(s); return NULL; }
        d_part_cond_qp_ws_create(&s->dim, s->block, &s->dim2, &s->pc_arg, &s->pc_ws, m2[2]);
        d_ocp_qp_create(&s->dim2, &s->qp2, m2[3]);
        d_ocp_qp_sol_create(&s->dim2, &s->sol2, m2[4]);
        d_ocp_qp_ipm_arg_create(&s->dim2, &s->arg2, m2[5]);
        d_ocp_qp_ipm_arg_set_default((enum hpipm_mode) mode, &s->arg2);
        d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &s->arg2);
        d_ocp_qp_ipm_arg_set_tol_stat(&tol_stat, &s->arg2);
        d_ocp_qp_ipm_arg_set_tol_eq(&tol_eq, &s->arg2);
        d_ocp_qp_ipm_arg_set_tol_ineq(&tol_ineq, &s->arg2);
        d_ocp_qp_ipm_arg_set_tol_comp(&tol_comp, &s->arg2);
        m2[6] = malloc(d_ocp_qp_ipm_ws_memsize(&s->dim2, &s->arg2));
        if (!m2[6]) { hp_free(s); return NULL; }
        d_ocp_qp_ipm_ws_create(&s->dim2, &s->arg2, &s->ws2, m2[6]);
    }
    for (k = 0; k <= N; ++k) {
        s->hidxs[k] = NULL;
        s->hidxs_rev[k] = NULL;
        s->hnull[k] = NULL;
    }
    (void) i;
    return s;
}

static double hp_now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double) t.tv_sec + 1e-9 * (double) t.tv_nsec;
}

/* iter_max: this solve's iteration cap (the caller's time bound; <= the workspace's own);
   times: out, seconds of the whole call and of HPIPM's interior-point loop alone. */
int hp_solve(void *h, double *stage, double *x, double *pi, double *lam, int *iter,
             int iter_max, double *times) {
    hp_t *s = (hp_t *) h;
    int N = s->N, k, i, status = -1, ox = 0, op = 0, ol = 0;
    double tmp_l[1024], tmp_u[1024], t0 = hp_now(), t1, t2;
    d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &s->arg);
    if (s->N2) d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &s->arg2);
    for (k = 0; k <= N; ++k) {
        const long *o = s->off + NOFF * k;
        if (k < N) {
            d_ocp_qp_set_A(k, stage + o[0], &s->qp);
            d_ocp_qp_set_B(k, stage + o[1], &s->qp);
            d_ocp_qp_set_b(k, stage + o[2], &s->qp);
        }
        d_ocp_qp_set_Q(k, stage + o[3], &s->qp);
        d_ocp_qp_set_S(k, stage + o[4], &s->qp);
        d_ocp_qp_set_R(k, stage + o[5], &s->qp);
        d_ocp_qp_set_q(k, stage + o[6], &s->qp);
        d_ocp_qp_set_r(k, stage + o[7], &s->qp);
        if (s->nbx[k]) {
            d_ocp_qp_set_idxbx(k, s->hidxbx[k], &s->qp);
            d_ocp_qp_set_lbx(k, stage + o[8], &s->qp);
            d_ocp_qp_set_ubx(k, stage + o[9], &s->qp);
            d_ocp_qp_set_lbx_mask(k, stage + o[12], &s->qp);
            d_ocp_qp_set_ubx_mask(k, stage + o[13], &s->qp);
        }
        if (s->nbu[k]) {
            d_ocp_qp_set_idxbu(k, s->hidxbu[k], &s->qp);
            d_ocp_qp_set_lbu(k, stage + o[10], &s->qp);
            d_ocp_qp_set_ubu(k, stage + o[11], &s->qp);
            d_ocp_qp_set_lbu_mask(k, stage + o[14], &s->qp);
            d_ocp_qp_set_ubu_mask(k, stage + o[15], &s->qp);
        }
    }
    if (s->N2) {
        d_part_cond_qp_cond(&s->qp, &s->qp2, &s->pc_arg, &s->pc_ws);
        t1 = hp_now();
        d_ocp_qp_ipm_solve(&s->qp2, &s->sol2, &s->arg2, &s->ws2);
        t2 = hp_now();
        d_ocp_qp_ipm_get_status(&s->ws2, &status);
        d_ocp_qp_ipm_get_iter(&s->ws2, iter);
        d_part_cond_qp_expand_sol(&s->qp, &s->sol2, &s->sol, &s->pc_arg, &s->pc_ws);
    } else {
        t1 = hp_now();
        d_ocp_qp_ipm_solve(&s->qp, &s->sol, &s->arg, &s->ws);
        t2 = hp_now();
        d_ocp_qp_ipm_get_status(&s->ws, &status);
        d_ocp_qp_ipm_get_iter(&s->ws, iter);
    }
    for (k = 0; k <= N; ++k) {
        d_ocp_qp_sol_get_x(k, &s->sol, x + ox); ox += s->nx[k];
        d_ocp_qp_sol_get_u(k, &s->sol, x + ox); ox += s->nu[k];
        if (k < N) { d_ocp_qp_sol_get_pi(k, &s->sol, pi + op); op += s->nx[k + 1]; }
        if (s->nbu[k]) {
            if (s->nbu[k] > 1024) return -2;
            d_ocp_qp_sol_get_lam_lbu(k, &s->sol, tmp_l);
            d_ocp_qp_sol_get_lam_ubu(k, &s->sol, tmp_u);
            for (i = 0; i < s->nbu[k]; ++i) lam[ol++] = tmp_u[i] - tmp_l[i];
        }
        if (s->nbx[k]) {
            if (s->nbx[k] > 1024) return -2;
            d_ocp_qp_sol_get_lam_lbx(k, &s->sol, tmp_l);
            d_ocp_qp_sol_get_lam_ubx(k, &s->sol, tmp_u);
            for (i = 0; i < s->nbx[k]; ++i) lam[ol++] = tmp_u[i] - tmp_l[i];
        }
    }
    times[0] = hp_now() - t0;
    times[1] = t2 - t1;
    return status;
}

/* One QP's data into the staging array and HPIPM's answer back into the toolkit's order
   (the index maps of the Python _DirectMap; the inputs copied into fixed buffers first).
   Dynamics row r (stage order) with diagonal d on x_{k+1}: f = -1/d scales its A and B
   entries, b becomes -f*b, the multiplier y = -pi/d. */
typedef struct {
    long n, m, n_h, n_a, n_lb, n_ub, n_lam;
    const long *h_sel, *h_dest, *a_sel, *a_dest, *a_rowpos, *diag_sel, *rows, *b_dest,
        *q_dest, *lb_var, *lb_dest, *ub_var, *ub_dest, *lam_var;
    const double *P, *A, *b, *q, *lb, *ub;
    double *stage, *d;
    const double *pi, *lam;
    double *y, *z;
} hp_map_t;

void hp_stage(const hp_map_t *s) {
    long i;
    for (i = 0; i < s->n_h; ++i) s->stage[s->h_dest[i]] = s->P[s->h_sel[i]];
    for (i = 0; i < s->m; ++i) s->d[i] = s->A[s->diag_sel[i]];
    for (i = 0; i < s->n_a; ++i)
        s->stage[s->a_dest[i]] = s->A[s->a_sel[i]] * (-1.0 / s->d[s->a_rowpos[i]]);
    for (i = 0; i < s->m; ++i)
        s->stage[s->b_dest[i]] = -(-1.0 / s->d[i]) * s->b[s->rows[i]];
    for (i = 0; i < s->n; ++i) s->stage[s->q_dest[i]] = s->q[i];
    for (i = 0; i < s->n_lb; ++i) s->stage[s->lb_dest[i]] = s->lb[s->lb_var[i]];
    for (i = 0; i < s->n_ub; ++i) s->stage[s->ub_dest[i]] = s->ub[s->ub_var[i]];
}

void hp_unstage(const hp_map_t *s) {
    long i;
    for (i = 0; i < s->m; ++i) s->y[s->rows[i]] = -s->pi[i] / s->d[i];
    for (i = 0; i < s->n; ++i) s->z[i] = 0.0;
    for (i = 0; i < s->n_lam; ++i) s->z[s->lam_var[i]] = s->lam[i];
}

/* numpy's max of an array propagates NaN (nmax); Python's max(a, b) keeps a unless b > a
   (pmax): the residuals below combine them exactly as QPProblem._residuals_numpy does. */
static double nmax(double m, double v) { return (v > m || v != v) ? v : m; }
static double pmax(double a, double b) { return b > a ? b : a; }

/* The residuals of QPProblem.residuals for a QP without G: P (CSC, full), q, A (CSC), b and
   the box lb ≤ x ≤ ub (±inf: none); out = primal, dual, gap, objective, complementarity,
   sign, z_sign, primal_scale, dual_scale, gap_scale, data_norm, q_norm. Returns 1 when x is
   not finite (the caller reports infinite residuals). work: n + m doubles. */
int hp_residuals(int n, int m, const int *pp, const int *pi, const double *px,
                 const double *q, const int *ap, const int *ai, const double *ax,
                 const double *b, const double *lb, const double *ub, const double *x,
                 const double *y, const double *z, int has_box, double *work, double *out) {
    int i, j, e, zany = 0;
    double *g = work, *Ax = work + n;
    double xPx = 0.0, qx = 0.0, gap, p_scale = 0.0, d_scale, g_scale, compl = 0.0;
    double sign = 0.0, primal = 0.0, dual = 0.0, data = 0.0, r1, r2, r3;
    for (j = 0; j < n; ++j) if (!(x[j] - x[j] == 0.0)) return 1;
    for (i = 0; i < n; ++i) g[i] = 0.0;
    for (i = 0; i < m; ++i) Ax[i] = 0.0;
    for (j = 0; j < n; ++j) {
        double xj = x[j];
        for (e = pp[j]; e < pp[j + 1]; ++e) g[pi[e]] += px[e] * xj;
        for (e = ap[j]; e < ap[j + 1]; ++e) Ax[ai[e]] += ax[e] * xj;
    }
    r1 = 0.0; r2 = 0.0;
    for (i = 0; i < n; ++i) {
        xPx += x[i] * g[i];
        qx += q[i] * x[i];
        r1 = nmax(r1, fabs(g[i]));
        r2 = nmax(r2, fabs(q[i]));
    }
    out[11] = r2;
    d_scale = pmax(r1, r2);
    gap = xPx + qx;
    g_scale = pmax(fabs(xPx), fabs(qx));
    for (i = 0; i < n; ++i) g[i] += q[i];
    if (m > 0) {
        double by = 0.0;
        r1 = -INFINITY; r2 = 0.0; r3 = 0.0;
        for (i = 0; i < m; ++i) {
            r1 = nmax(r1, fabs(Ax[i] - b[i]));
            r2 = nmax(r2, fabs(Ax[i]));
            r3 = nmax(r3, fabs(b[i]));
        }
        primal = pmax(primal, r1);
        p_scale = pmax(pmax(p_scale, r2), r3);
        data = pmax(data, r3);
        if (y) {
            r1 = 0.0;
            for (i = 0; i < m; ++i) by += b[i] * y[i];
            for (j = 0; j < n; ++j) {
                double s = 0.0;
                for (e = ap[j]; e < ap[j + 1]; ++e) s += ax[e] * y[ai[e]];
                g[j] += s;
                r1 = nmax(r1, fabs(s));
            }
            d_scale = pmax(d_scale, r1);
            gap += by;
            g_scale = pmax(g_scale, fabs(by));
        }
    }
    if (has_box) {
        double lo = -INFINITY, hi = -INFINITY, fl = 0.0, fu = 0.0;
        r1 = 0.0;
        for (j = 0; j < n; ++j) {
            r1 = nmax(r1, fabs(x[j]));
            lo = nmax(lo, lb[j] - x[j]);
            hi = nmax(hi, x[j] - ub[j]);
            if (isfinite(lb[j])) fl = nmax(fl, fabs(lb[j]));
            if (isfinite(ub[j])) fu = nmax(fu, fabs(ub[j]));
        }
        p_scale = pmax(p_scale, r1);
        primal = pmax(primal, lo);
        p_scale = pmax(p_scale, fl);
        primal = pmax(primal, hi);
        p_scale = pmax(p_scale, fu);
        data = pmax(pmax(data, fl), fu);
        if (z) for (j = 0; j < n; ++j) if (z[j] != 0.0) { zany = 1; break; }
    }
    if (zany) {
        /* upper bounds with the positive parts, then lower bounds with the negative parts */
        double tu = 0.0, tl = 0.0, cu = 0.0, cl = 0.0, su = 0.0, sl = 0.0, zm = 0.0;
        int inf_u = 0, inf_l = 0;
        for (j = 0; j < n; ++j) {
            double zj = z[j], up, lo;
            up = zj != zj ? zj : (zj > 0.0 ? zj : 0.0);
            lo = zj != zj ? zj : (zj < 0.0 ? zj : 0.0);
            g[j] += zj;
            zm = nmax(zm, fabs(zj));
            if (isfinite(ub[j])) {
                tu += ub[j] * up;
                cu = nmax(cu, fabs(up * (ub[j] - x[j])));
            } else {
                inf_u = 1;
                su = nmax(su, fabs(up));
            }
            if (isfinite(lb[j])) {
                tl += lb[j] * lo;
                cl = nmax(cl, fabs(lo * (-(lb[j] - x[j]))));
            } else {
                inf_l = 1;
                sl = nmax(sl, fabs(lo));
            }
        }
        d_scale = pmax(d_scale, zm);
        gap += tu;
        g_scale = pmax(g_scale, fabs(tu));
        compl = pmax(compl, cu);
        if (inf_u) sign = pmax(sign, su);
        gap += tl;
        g_scale = pmax(g_scale, fabs(tl));
        compl = pmax(compl, cl);
        if (inf_l) sign = pmax(sign, sl);
    }
    for (j = 0; j < n; ++j) dual = nmax(dual, fabs(g[j]));
    out[0] = primal; out[1] = n ? dual : 0.0; out[2] = fabs(gap); out[3] = 0.5 * xPx + qx;
    out[4] = compl; out[5] = sign; out[6] = 0.0; out[7] = p_scale; out[8] = d_scale;
    out[9] = g_scale; out[10] = data;
    return 0;
}
"""


def casadi_dir() -> Path:
    """The folder of the installed CasADi package (its HPIPM headers and libraries)."""
    import casadi

    return Path(casadi.__file__).parent


def load() -> ctypes.CDLL | None:
    """Build the C layer once (cached by hash) and load it; None when it cannot be built.

    Needs a C compiler and CasADi's ``include/hpipm_*.h``, ``libhpipm.so`` and
    ``libblasfeo.so``; ``MPC_CASADI_PURE_PYTHON`` or ``MPC_CASADI_HPIPM_PLUGIN`` disables it
    (the backend then calls CasADi's ``conic`` plugin).
    """
    if os.environ.get("MPC_CASADI_PURE_PYTHON") or os.environ.get("MPC_CASADI_HPIPM_PLUGIN"):
        return None
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    cdir = casadi_dir()
    inc = cdir / "include"
    if cc is None or not (inc / "hpipm_d_ocp_qp_ipm.h").exists():
        return None
    if not (cdir / "libhpipm.so").exists() or not (cdir / "libblasfeo.so").exists():
        return None
    key = SOURCE + str(cdir)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    target = cache_dir() / f"hpipm_direct_{digest}.so"
    try:
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                src = Path(tmp) / "hpipm_direct.c"
                src.write_text(SOURCE)
                out = Path(tmp) / target.name
                subprocess.run(
                    [cc, "-std=c99", "-O2", "-fPIC", "-shared", f"-I{inc}", str(src), "-o",
                     str(out), f"-L{cdir}", "-lhpipm", "-lblasfeo", f"-Wl,-rpath,{cdir}",
                     "-lm"],
                    check=True, capture_output=True, timeout=120,
                )
                os.replace(out, target)
        lib = ctypes.CDLL(str(target))
    except (OSError, subprocess.SubprocessError):
        return None
    vp, ip, dp = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    lib.hp_create.restype = vp
    lib.hp_create.argtypes = [ip, vp, vp, vp, vp, vp, vp, vp, ip, ip, dp, dp, dp, dp, ip, vp]
    lib.hp_solve.restype = ip
    lib.hp_solve.argtypes = [vp, vp, vp, vp, vp, vp, ip, vp]
    lib.hp_residuals.restype = ip
    lib.hp_residuals.argtypes = [ip, ip] + [vp] * 13 + [ip, vp, vp]
    lib.hp_free.restype = None
    lib.hp_free.argtypes = [vp]
    for name in ("hp_stage", "hp_unstage"):
        getattr(lib, name).restype = None
        getattr(lib, name).argtypes = [vp]
    return lib


class StageMap(ctypes.Structure):
    """The C layer's ``hp_map_t``: counts, index maps and buffers of :func:`hp_stage`."""

    _fields_ = (
        [(k, ctypes.c_long) for k in ("n", "m", "n_h", "n_a", "n_lb", "n_ub", "n_lam")]
        + [(k, ctypes.c_void_p) for k in (
            "h_sel", "h_dest", "a_sel", "a_dest", "a_rowpos", "diag_sel", "rows", "b_dest",
            "q_dest", "lb_var", "lb_dest", "ub_var", "ub_dest", "lam_var", "P", "A", "b", "q",
            "lb", "ub", "stage", "d", "pi", "lam", "y", "z")]
    )


_LIB: Any = None
_LOADED = False


def library() -> ctypes.CDLL | None:
    """The loaded C layer (built at the first call), or None."""
    global _LIB, _LOADED
    if not _LOADED:
        _LIB = load()
        _LOADED = True
    return _LIB


class DirectWorkspace:
    """HPIPM's dimensions, QP, solution and IPM workspace for one stage pattern.

    Parameters
    ----------
    nx, nu, nbx, nbu
        Per stage 0…N: state and input sizes, numbers of bounded states and inputs.
    idxbx, idxbu
        The bounded states and inputs of every stage (local indices), concatenated.
    offsets
        ``(N+1, 16)`` offsets into the staging array of each stage's A, B, b, Q, S, R, q, r,
        lbx, ubx, lbu, ubu and the four bound masks (HPIPM's column-major blocks).
    size
        Length of the staging array.
    mode, iter_max, tols
        HPIPM's preset (0 speed_abs … 3 robust), iteration cap and the stationarity,
        equality, inequality and complementarity tolerances.
    blocks
        HPIPM's partial condensing: the number of stages in each block (summing to N; None:
        none).

    """

    def __init__(self, lib: ctypes.CDLL, nx: np.ndarray, nu: np.ndarray, nbx: np.ndarray,
                 nbu: np.ndarray, idxbx: np.ndarray, idxbu: np.ndarray, offsets: np.ndarray,
                 size: int, mode: int, iter_max: int, tols: tuple[float, ...],
                 blocks: np.ndarray | None = None) -> None:
        self._lib = lib
        i32 = np.int32
        self._keep = [np.ascontiguousarray(a, dtype=i32) for a in (nx, nu, nbx, nbu)]
        self._keep += [np.ascontiguousarray(idxbx, dtype=i32).reshape(-1),
                       np.ascontiguousarray(idxbu, dtype=i32).reshape(-1)]
        off = np.ascontiguousarray(offsets, dtype=np.int64).reshape(-1)
        self._keep.append(off)
        ptrs = [a.ctypes.data for a in self._keep]
        N = len(nx) - 1
        n2 = 0
        bptr = None
        if blocks is not None and 1 < len(blocks) + 1 <= N:
            blk = np.ascontiguousarray(blocks, dtype=i32)
            self._keep.append(blk)
            n2, bptr = int(blk.size), blk.ctypes.data
        handle = lib.hp_create(N, *ptrs, int(mode), int(iter_max), *map(float, tols), n2, bptr)
        if not handle:
            raise MemoryError("HPIPM workspace allocation failed")
        self._handle = handle
        n = int(np.sum(nx) + np.sum(nu))
        self.stage = np.zeros(size)
        self.x = np.zeros(n)
        self.pi = np.zeros(int(np.sum(nx[1:])))
        self.lam = np.zeros(int(np.sum(nbx) + np.sum(nbu)))
        self._iter = ctypes.c_int(0)
        self.iter_max = int(iter_max)
        #: Seconds of the last :meth:`solve`: the whole C call, HPIPM's interior-point loop.
        self.times = np.zeros(2)
        self._args = (handle, self.stage.ctypes.data, self.x.ctypes.data, self.pi.ctypes.data,
                      self.lam.ctypes.data, ctypes.addressof(self._iter))
        self._times_ptr = self.times.ctypes.data

    def solve(self, iter_max: int | None = None) -> tuple[int, int]:
        """Solve the QP in :attr:`stage`; returns ``(HPIPM status, iterations)``.

        ``iter_max``: this solve's iteration cap (None: the workspace's own; a larger value is
        cut to it). :attr:`times` holds the seconds the call and its interior point took.
        """
        cap = self.iter_max if iter_max is None else min(int(iter_max), self.iter_max)
        status = self._lib.hp_solve(*self._args, cap, self._times_ptr)
        return int(status), int(self._iter.value)

    def __del__(self) -> None:
        handle = getattr(self, "_handle", None)
        if handle:
            self._lib.hp_free(handle)
            self._handle = None
