"""The NMPC C step in float and double, with the innovation gate, on the host and on the Cortex-M4.

Usage: ``python experiments/nmpc_codegen/run_embedded.py [--steps 300] [--m4-steps 100]``.

For each precision: (a) a clean closed loop surface → 1 m (the C step and the Python RTI each on
its own tank simulator, same noise), (b) a closed loop with outliers (rejected by the gate) and a
sustained jump (re-acquired), (c) the host C loop (``nmpc_bench.c``) and (d) the QEMU mps2-an386
replay (``nmpc_embedded.c``) of the Python closed loop (b)'s measurements: inputs against the
Python RTI and the host build, sizes, instructions per step, stack; (e) the two host C loops
interleaved in one run (CPU time, medians).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from mpc_casadi.codegen import compile_nmpc, nmpc_condense
from mpc_casadi.codegen.build import arm_size
from mpc_casadi.codegen.nmpc_embedded import (
    build_nmpc_cortex_m4,
    run_nmpc_bench,
    run_nmpc_qemu,
    write_nmpc_trace,
    write_nmpc_trace_file,
)
from mpc_casadi.codegen.nmpc_generator import generate_nmpc
from mpc_casadi.codegen.nmpc_runtime import build_nmpc
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS, tank_simulator
from mpc_casadi.nmpc import NMPCController, NMPCSettings

R = np.array([1.0, 0.0])


#: Moves of :func:`make` (``--Nc``).
NC = [8]


def make() -> NMPCController:
    """README's nonlinear block (Np = 50, Nc = 8, DAQP) with the default (derived) gate."""
    s = NMPCSettings(Np=50, dt=0.1, Nc=NC[0], output_weight=[20.0, 50.0], solver="rti")
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp",
                          x0=[0, 0, 0, 0, 0.7, 0.7], u0=[0.7, 0.7])


def faults(steps: int) -> dict[int, np.ndarray]:
    """Two NaN samples, two outliers (rejected), a 12-step jump to 3 m (re-acquired)."""
    f = {40: np.full(2, np.nan), 41: np.full(2, np.nan), 60: np.array([5.0, 0.0]),
         61: np.array([5.0, 0.0])}
    f.update({k: np.array([3.0, 0.0]) for k in range(100, 112)})
    return {k: v for k, v in f.items() if k < steps}


def loops(py, cc, steps: int, fault: dict) -> dict:
    """Both controllers on their own simulator; worst |Δu|, gate verdicts, depths."""
    sp, sc = tank_simulator(), tank_simulator()
    yp, yc = sp.measure(), sc.measure()
    worst, gates, depth_p, depth_c, ys, us = 0.0, [], [], [], [], []
    for k in range(steps):
        if k in fault:
            yp = yc = fault[k].copy()
        ys.append(np.array(yp))
        up, uc = py.make_step(yp, R), cc.make_step(yc, R)
        us.append(up)
        worst = max(worst, float(np.max(np.abs(up - uc))))
        gates.append(cc.last_info["gate"])
        yp, yc = sp.make_step(up), sc.make_step(uc)
        depth_p.append(sp.x[0])
        depth_c.append(sc.x[0])
    return {"worst": worst, "gates": np.array(gates), "depth_p": np.array(depth_p),
            "depth_c": np.array(depth_c), "ys": np.array(ys), "us": np.array(us)}


def settle(depth: np.ndarray, band: float = 0.05) -> float:
    """Time [s] after which the depth stays within ``band`` of 1 m (NaN: never)."""
    out = np.abs(depth - 1.0) > band
    if out[-1]:
        return float("nan")
    last = np.nonzero(out)[0]
    return 0.1 * (int(last[-1]) + 1 if last.size else 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--m4-steps", type=int, default=130)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--opt", default="-O2", help="arm-none-eabi-gcc optimisation")
    ap.add_argument("--Nc", type=int, default=8, help="moves (N = 50)")
    ap.add_argument("--condensing", default="auto", choices=("auto", *nmpc_condense.IMPLS),
                    help="the C step's condensing (auto: nmpc_condense.chosen_impl)")
    a = ap.parse_args()
    NC[0] = a.Nc
    with nmpc_condense.forced(None if a.condensing == "auto" else a.condensing):
        print("uptime:", os.popen("uptime").read().strip(), "| Nc:", a.Nc, "| condensing:",
              nmpc_condense.chosen_impl(make().ocp), "| DAQP warm start:",
              nmpc_condense.warm_start(make().ocp))
        _main(a)


def _main(a: argparse.Namespace) -> None:
    benches = {}
    with tempfile.TemporaryDirectory() as root:
        for prec in ("double", "float"):
            tmp = Path(root) / prec
            print(f"\n=== {prec}")
            t0 = time.perf_counter()
            cc = compile_nmpc(make(), Path(tmp) / "lib", precision=prec)
            print(f"generate + gcc -O3: {time.perf_counter() - t0:.1f} s")
            clean = loops(make(), cc, a.steps, {})
            print(f"(a) clean loop {a.steps} steps: max |u_py - u_C| = {clean['worst']:.2e} N; "
                  f"settling (±5 cm) Python {settle(clean['depth_p']):.1f} s, C "
                  f"{settle(clean['depth_c']):.1f} s; final depth Python "
                  f"{clean['depth_p'][-1]:.6f}, C {clean['depth_c'][-1]:.6f} m; "
                  f"max |depth_py - depth_C| "
                  f"{np.max(np.abs(clean['depth_p'] - clean['depth_c'])):.2e}")
            cc.reset()
            py = make()
            fl = loops(py, cc, min(a.steps, 150), faults(a.steps))
            g = fl["gates"]
            print(f"(b) fault loop {len(g)} steps: max |Δu| = {fl['worst']:.2e} N; C gate: "
                  f"{int(np.sum(g == 1))} rejected, {int(np.sum(g == 2))} re-acquired (steps "
                  f"{np.nonzero(g == 2)[0].tolist()}); Python: invalid measurements "
                  f"{py.counters.invalid_measurement} (incl. 2 NaN), re-acquired "
                  f"{py.counters.reacquired}")
            # (c) host C loop on the Python loop's measurements
            K = min(a.m4_steps, len(fl["ys"]))
            ys, us = fl["ys"][:K], fl["us"][:K]
            ref = make()
            bundle = generate_nmpc(ref, Path(tmp) / "m4", precision=prec)
            tf = write_nmpc_trace_file(Path(tmp) / "trace.txt", ref, ys, np.tile(R, (len(ys), 1)))
            exe = build_nmpc(bundle, Path(tmp) / "bench", shared=False,
                             extra_sources=(bundle.folder / "nmpc_bench.c",))
            u_host, st = run_nmpc_bench(exe, tf, len(ys), a.repeats)
            benches[prec] = (exe, tf, len(ys))
            print(f"(c) host C loop: median {st['median_us']:.1f} µs, min {st['min_us']:.1f} µs "
                  f"CPU per step ({int(st['steps'])} steps); max |u_host - u_py| on the replayed "
                  f"Python trace: {np.max(np.abs(u_host - us)):.2e}")
            tr = write_nmpc_trace(bundle, ref, ys, np.tile(R, (len(ys), 1)))
            t0 = time.perf_counter()
            elf, objs = build_nmpc_cortex_m4(bundle, tr, bundle.folder / "prog.elf", opt=a.opt)
            t_build = time.perf_counter() - t0
            t0 = time.perf_counter()
            run = run_nmpc_qemu(elf, 2, timeout=900)
            t_run = time.perf_counter() - t0
            ins = run.instructions
            Z, U = ref.trajectory
            n_trace = ys.size + 2 * len(ys) + Z.size + U.size + Z.shape[1] + U.shape[1]
            size = arm_size(elf)
            print(f"(d) Cortex-M4 ({a.opt}, build {t_build:.0f} s, QEMU {t_run:.1f} s): "
                  f"{len(run.u)} steps, sources {np.bincount(run.source, minlength=3).tolist()}, "
                  f"gate rejects {int(np.sum(run.gate == 1))}; max |u_M4 - u_host| = "
                  f"{np.max(np.abs(run.u - u_host)):.2e}; max |u_M4 - u_py| "
                  f"{np.max(np.abs(run.u - us)):.2e}")
            print(f"    ELF text/data/bss {size['text']}/{size['data']}/{size['bss']} B; step "
                  f"objects {objs['text']}/{objs['data']}/{objs['bss']} B; trace data "
                  f"{n_trace * run.real_bytes} B (in text); "
                  f"stack {run.stack_bytes} B")
            print(f"    instructions per step (QEMU -icount, ±40): median {np.median(ins):.0f}, "
                  f"min {ins.min()}, max {ins.max()}; DAQP iterations median "
                  f"{np.median(run.iterations):.0f}, max {run.iterations.max()}")
        # (e) the two host C loops interleaved: 6 rounds, each round both, the order alternating
        med = {p: [] for p in benches}
        for k in range(6):
            for prec in (("double", "float") if k % 2 == 0 else ("float", "double")):
                exe, tf, n = benches[prec]
                med[prec].append(run_nmpc_bench(exe, tf, n, 5)[1]["median_us"])
        print("\n(e) host C loops interleaved (6 rounds x 5 passes): median of the medians "
              + ", ".join(f"{p} {np.median(v):.1f} µs" for p, v in med.items())
              + f"; float / double {np.median(med['float']) / np.median(med['double']):.2f}")
    print("\nuptime:", os.popen("uptime").read().strip())


if __name__ == "__main__":
    main()
