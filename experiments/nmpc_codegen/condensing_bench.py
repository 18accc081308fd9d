"""The condensed-QP function alone in generated C: interval graph, MX graph, fixed C.

Usage: ``python experiments/nmpc_codegen/condensing_bench.py [--Nc 8,50] [--graphs
interval,mx,c] [--python]``.
README's block (N = 50, Delphin2, DAQP limits) at a perturbed trajectory; for each graph of
:mod:`mpc_casadi.nmpc.condensing` (and ``c``: :mod:`mpc_casadi.codegen.nmpc_condense`, the
CasADi stage function and the fixed ``nmpc_condense.c``): the agreement with the numpy
condensing, then the function emitted by ``casadi.CodeGenerator``, compiled with gcc -O3
-ffp-contract=off (as the C step) and called 2 000 times in a C loop
(``clock_gettime(CLOCK_PROCESS_CPUTIME_ID)`` around each call): median and minimum, work
memory, text size of the benchmark binary, gcc wall time.
``--python``: instead, the Python ``compile=True`` preparation (``CasadiCondensing`` compiled,
called through CasADi's ``external``) against the compiled linearisation + numpy condensing,
300 interleaved calls each, CPU medians.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.codegen import nmpc_condense
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.nmpc.condensing import CasadiCondensing, condensed_qp_function
from mpc_casadi.shell.fallback import FallbackSettings

MAIN = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "f.h"
static int cmp(const void* a, const void* b)
{
    double x = *(const double*)a, y = *(const double*)b;
    return x < y ? -1 : x > y;
}
int main(int argc, char** argv)
{
    int reps = atoi(argv[1]), i, k, r, n_in = nmpc_condensed_qp_n_in();
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    nmpc_condensed_qp_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    const double** arg = malloc(sizeof(double*) * sz_arg);
    double** res = malloc(sizeof(double*) * sz_res);
    casadi_int* iw = malloc(sizeof(casadi_int) * (sz_iw + 1));
    double* w = malloc(sizeof(double) * (sz_w + 1));
    FILE* fp = fopen(argv[2], "r");
    for (i = 0; i < n_in; ++i) {
        const casadi_int* sp = nmpc_condensed_qp_sparsity_in(i);
        double* v = malloc(sizeof(double) * sp[0] * sp[1]);
        for (k = 0; k < sp[0] * sp[1]; ++k) {
            if (fscanf(fp, "%lf", &v[k]) != 1) return 1;
        }
        arg[i] = v;
    }
    res[0] = malloc(sizeof(double) * nmpc_condensed_qp_sparsity_out(0)[0]);
    double* t = malloc(sizeof(double) * reps);
    for (r = 0; r < reps; ++r) {
        struct timespec a, b;
        clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &a);
        nmpc_condensed_qp(arg, res, iw, w, 0);
        clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &b);
        t[r] = (b.tv_sec - a.tv_sec) * 1e6 + (b.tv_nsec - a.tv_nsec) * 1e-3;
    }
    qsort(t, reps, sizeof(double), cmp);
    printf("%g %g %lld\n", t[reps / 2], t[0], (long long)sz_w);
    return 0;
}
"""


#: For the fixed C: the CasADi-style entry points MAIN reads (from the interval graph's).
C_WRAP = r"""
#include "f.h"
static const casadi_int sp_in[3][%(len)d] = {%(sp_in)s};
static const casadi_int sp_out[3] = {%(nout)d, 1, 0};
casadi_int nmpc_condensed_qp_n_in(void) { return 3; }
int nmpc_condensed_qp_work(casadi_int* a, casadi_int* r, casadi_int* i, casadi_int* w)
{ *a = 3; *r = 1; *i = 0; *w = 0; return 0; }
const casadi_int* nmpc_condensed_qp_sparsity_in(casadi_int i) { return sp_in[i]; }
const casadi_int* nmpc_condensed_qp_sparsity_out(casadi_int i) { (void)i; return sp_out; }
"""


def c_loop(fun: ca.Function, args: list[np.ndarray], reps: int = 2000,
           ocp: Any = None) -> dict[str, float]:
    """Median and minimum CPU µs per call of ``fun`` in a C loop, work size, text, gcc time.

    With ``ocp``: ``fun`` is the stage function of the fixed-C condensing of ``ocp``.
    """
    d = Path(tempfile.mkdtemp(prefix="cond_bench_"))
    gen = ca.CodeGenerator("nmpc_funcs.c" if ocp is not None else "f.c",
                           {"with_header": True, "casadi_real": "double"})
    gen.add(fun)
    gen.generate(str(d) + "/")
    (d / "main.c").write_text(MAIN)
    srcs = [str(d / "main.c")]
    if ocp is not None:
        srcs += [str(d / "nmpc_funcs.c"), *map(str, nmpc_condense.write_sources(
            ocp, fun, d, "double")), str(d / "wrap.c")]
        (d / "f.h").write_text(
            '#include "nmpc_funcs.h"\nint nmpc_condensed_qp(const double**, double**, '
            'casadi_int*, double*, int);\ncasadi_int nmpc_condensed_qp_n_in(void);\n'
            'int nmpc_condensed_qp_work(casadi_int*, casadi_int*, casadi_int*, casadi_int*);\n'
            'const casadi_int* nmpc_condensed_qp_sparsity_in(casadi_int);\n'
            'const casadi_int* nmpc_condensed_qp_sparsity_out(casadi_int);\n')
        shapes = [(ocp.nz, ocp.N + 1), (ocp.nu, ocp.Nc), (ocp.nu, 1)]
        rows = [f"{{{r}, {c}}}" for r, c in shapes]
        (d / "wrap.c").write_text(C_WRAP % {"len": 2, "sp_in": ", ".join(rows),
                                            "nout": sum(nmpc_condense.packed_sizes(ocp).values())})
    else:
        srcs.append(str(d / "f.c"))
    vals = np.concatenate([np.asarray(a, dtype=float).reshape(-1) for a in args])
    (d / "in.txt").write_text(" ".join(repr(float(v)) for v in vals))
    t0 = time.perf_counter()
    subprocess.run(["gcc", "-O3", "-std=c99", "-ffp-contract=off", "-I", str(d), "-o",
                    str(d / "bench"), *srcs, "-lm"], check=True, capture_output=True)
    gcc_s = time.perf_counter() - t0
    out = subprocess.run([str(d / "bench"), str(reps), str(d / "in.txt")], capture_output=True,
                         text=True, check=True).stdout.split()
    size = subprocess.run(["size", str(d / "bench")], capture_output=True, text=True).stdout
    return {"median_us": float(out[0]), "min_us": float(out[1]), "work_doubles": int(out[2]),
            "text_kB": int(size.split("\n")[1].split()[0]) / 1e3, "gcc_s": gcc_s}


def python_path(ocp: Any, Z: np.ndarray, U: np.ndarray, up: np.ndarray,
                graphs: list[str]) -> None:
    """CPU ms per preparation: each graph compiled (gcc -O2) against linearise + numpy."""
    conds = {}
    for g in graphs:
        t0 = time.perf_counter()
        conds[g] = CasadiCondensing(ocp, compile=True, graph=g)
        print(f"  {g}: generate + gcc -O2 {time.perf_counter() - t0:.1f} s wall", flush=True)
    t: dict[str, list[float]] = {g: [] for g in ["numpy", *graphs]}
    for _ in range(300):
        for g in t:
            c0 = time.process_time()
            if g == "numpy":
                ocp.condensed(ocp.linearize(Z, U), up)
            else:
                conds[g].subproblem(Z, U, up)
            t[g].append(time.process_time() - c0)
    print(f"N = 50, Nc = {ocp.Nc}, compile=True preparation, CPU ms (median): " + ", ".join(
        f"{g} {1e3 * float(np.median(v)):.3f}" for g, v in t.items()), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--Nc", default="8")
    ap.add_argument("--graphs", default="interval,mx,c")
    ap.add_argument("--python", action="store_true", help="the compile=True preparation")
    a = ap.parse_args()
    print("uptime:", os.popen("uptime").read().strip(), flush=True)
    for Nc in (int(v) for v in a.Nc.split(",")):
        s = NMPCSettings(Np=50, dt=0.1, Nc=Nc, output_weight=[20.0, 50.0], solver="rti",
                         compile=a.python)
        ctrl = NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp",
                              x0=[0, 0, 0, 0, 0.7, 0.7], u0=[0.7, 0.7],
                              fallback=FallbackSettings(max_innovation=np.inf))
        ocp = ctrl.ocp
        Z, U = ctrl.trajectory
        rng = np.random.default_rng(1)
        U = U + 0.3 * rng.standard_normal(U.shape)
        Z = Z + 0.01 * rng.standard_normal(Z.shape)
        up = U[0] - 0.1
        ref = ocp.condensed(ocp.linearize(Z, U), up)
        if a.python:
            python_path(ocp, Z, U, up, a.graphs.split(","))
            continue
        for g in a.graphs.split(","):
            if g == "c":  # the agreement is checked by tests/test_codegen_nmpc_condense.py
                err = float("nan")
                res = c_loop(nmpc_condense.stage_function(ocp), [Z, U, up], ocp=ocp)
            else:
                new = CasadiCondensing(ocp, graph=g).subproblem(Z, U, up)
                err = max(float(np.abs(getattr(new, n) - getattr(ref, n)).max()
                                / max(1.0, float(np.abs(getattr(ref, n)).max())))
                          for n in ("P", "q0", "Qz", "Qr", "h0"))
                res = c_loop(condensed_qp_function(ocp, g), [Z, U, up])
            print(f"N = 50, Nc = {Nc} (nU = {ocp.n_du}), {g} graph: relative difference to "
                  f"numpy {err:.1e}; " + ", ".join(f"{k} {v:.4g}" for k, v in res.items()),
                  flush=True)
    print("uptime:", os.popen("uptime").read().strip())


if __name__ == "__main__":
    main()
