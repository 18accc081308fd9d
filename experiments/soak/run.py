"""Soak test: 24 h at 10 Hz (864 000 steps) of the onboard Delphin2 MPC, memory and step time.

The controller is the onboard one (``delphin2_controller(ONBOARD)``: 4-state model, Np = 100,
Nc = 8, R̄ = 12·I, Hildreth with the paper's 30 sweeps, first-move limits). For speed the plant
is **linear**: the 6-state model with thruster lag (eq. 6), discretised by ZOH at 0.1 s, about
the hover trim, with 1 cm / 0.2° Gaussian sensor noise and 0.1 % NaN dropouts. The depth demand
repeats the lake hover test (1 m → 2 m → 1 m, 120 s each).

Every ``--sample-every`` steps the process RSS (``/proc/self/statm``) and, with
``--tracemalloc``, the Python heap traced by :mod:`tracemalloc` are sampled; every step's
``make_step`` wall time is kept. The first and last deciles are compared: memory and step time
are called flat when the last decile's median is within ``--tolerance`` (relative, plus 1 MB
for memory) of the first decile's. Writes ``results/samples.csv``, ``results/summary.json`` and
``results/soak.png``. ``--record`` keeps the controller's per-step log (the library default),
which grows without bound.
"""

from __future__ import annotations

import argparse
import csv
import gc
import json
import os
import sys
import time
import tracemalloc
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from tqdm import tqdm

from mpc_casadi.delphin2 import delphin2_linear, hover_trim
from mpc_casadi.delphin2.presets import CONTROL_PERIOD, ONBOARD, delphin2_controller

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    """Resident set size of this process [MB]."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * PAGE / 2**20


def setpoint(k: int) -> np.ndarray:
    """Lake hover test: 1 m, 2 m, 1 m, ... 120 s each, pitch 0."""
    return np.array([1.0 if (k // 1200) % 2 == 0 else 2.0, 0.0])


def deciles(values: np.ndarray) -> list[np.ndarray]:
    return np.array_split(values, 10)


def main(argv: list[str] | None = None) -> int:
    """Run the soak and report whether memory and step time stay flat."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=864_000, help="default: 24 h at 10 Hz")
    ap.add_argument("--sample-every", type=int, default=2000)
    ap.add_argument("--tracemalloc", action="store_true", help="also trace the Python heap")
    ap.add_argument("--record", action="store_true", help="keep the controller's step log")
    ap.add_argument("--tolerance", type=float, default=0.02, help="relative; memory +1 MB")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)

    ctrl = delphin2_controller(ONBOARD, record=args.record)
    plant = delphin2_linear(variant="paper", thruster_lag=True).discretize(CONTROL_PERIOD)
    _, u_trim = hover_trim(thruster_lag=True)
    x = np.zeros(plant.nx)  # deviation from hover at the surface
    x[4:] = 0.7 - u_trim  # thrusters turning at the minimum
    rng = np.random.default_rng(args.seed)
    noise = np.array([0.01, np.deg2rad(0.2)])
    steps = args.steps
    # np.full writes every page now: lazily committed pages of np.empty/np.zeros would otherwise
    # show up as ~10 MB of RSS "growth" over 864k steps that is the harness, not the controller
    step_time = np.full(steps, np.nan, dtype=np.float64)
    depth = np.full(steps, np.nan, dtype=np.float32)
    samples = []
    if args.tracemalloc:
        tracemalloc.start()
    gc.collect()
    t_start = time.perf_counter()
    for k in tqdm(range(steps), mininterval=2.0, desc="soak"):
        y = plant.C @ x + noise * rng.standard_normal(2)
        if rng.random() < 1e-3:
            y[:] = np.nan
        t0 = time.perf_counter()
        u = ctrl.make_step(y, setpoint(k))
        step_time[k] = time.perf_counter() - t0
        x = plant.A @ x + plant.B @ (u - u_trim)
        depth[k] = x[0]
        if k % args.sample_every == 0 or k == steps - 1:
            row = {"step": k, "rss_mb": rss_mb(), "gc_objects": len(gc.get_objects())}
            if args.tracemalloc:
                cur, peak = tracemalloc.get_traced_memory()
                row["traced_mb"] = cur / 2**20
                row["traced_peak_mb"] = peak / 2**20
            lo = max(0, k - args.sample_every + 1)
            win = step_time[lo : k + 1]
            row["step_us_median"] = 1e6 * float(np.median(win))
            row["step_us_p99"] = 1e6 * float(np.percentile(win, 99))
            row["step_us_max"] = 1e6 * float(np.max(win))
            samples.append(row)
    wall = time.perf_counter() - t_start

    args.out.mkdir(parents=True, exist_ok=True)
    keys = list(samples[0])
    with open(args.out / "samples.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(samples)

    mem_key = "traced_mb" if args.tracemalloc else "rss_mb"
    mem = np.array([s[mem_key] for s in samples])
    rss = np.array([s["rss_mb"] for s in samples])
    d_mem = deciles(mem)
    d_rss = deciles(rss)
    d_t = deciles(step_time * 1e6)
    first_mem, last_mem = float(np.median(d_mem[0])), float(np.median(d_mem[-1]))
    first_rss, last_rss = float(np.median(d_rss[0])), float(np.median(d_rss[-1]))
    first_t, last_t = float(np.median(d_t[0])), float(np.median(d_t[-1]))
    p99_first, p99_last = float(np.percentile(d_t[0], 99)), float(np.percentile(d_t[-1], 99))
    mem_flat = last_mem <= first_mem * (1 + args.tolerance) + 1.0
    rss_flat = last_rss <= first_rss * (1 + args.tolerance) + 1.0
    time_flat = last_t <= first_t * (1 + args.tolerance)
    summary = {
        "steps": steps,
        "simulated_hours": steps * CONTROL_PERIOD / 3600,
        "wall_s": wall,
        "record": args.record,
        "tracemalloc": args.tracemalloc,
        "memory_metric": mem_key,
        "memory_first_decile_median_mb": first_mem,
        "memory_last_decile_median_mb": last_mem,
        "rss_first_decile_median_mb": first_rss,
        "rss_last_decile_median_mb": last_rss,
        "rss_max_mb": float(rss.max()),
        "step_us_first_decile_median": first_t,
        "step_us_last_decile_median": last_t,
        "step_us_first_decile_p99": p99_first,
        "step_us_last_decile_p99": p99_last,
        "step_us_max": float(1e6 * step_time.max()),
        "memory_flat": bool(mem_flat and rss_flat),
        "step_time_flat": bool(time_flat),
        "counters": {
            "qp": ctrl.counters.qp,
            "shifted_plan": ctrl.counters.shifted_plan,
            "hold": ctrl.counters.hold,
            "invalid_measurement": ctrl.counters.invalid_measurement,
            "statuses": ctrl.counters.statuses,
        },
        "depth_range_m": [float(depth.min()), float(depth.max())],
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    hours = np.array([s["step"] for s in samples]) * CONTROL_PERIOD / 3600
    ax1.plot(hours, rss, label="RSS [MB]")
    if args.tracemalloc:
        ax1.plot(hours, mem, label="traced Python heap [MB]")
    ax1.set_ylabel("memory [MB]")
    ax1.legend()
    ax1.grid(alpha=0.3)
    ax2.plot(hours, [s["step_us_median"] for s in samples], label="median per window")
    ax2.plot(hours, [s["step_us_p99"] for s in samples], label="p99 per window", alpha=0.7)
    ax2.set_yscale("log")
    ax2.set_ylabel("make_step time [µs]")
    ax2.set_xlabel("simulated time [h]")
    ax2.legend()
    ax2.grid(alpha=0.3)
    fig.suptitle(f"Soak: onboard Delphin2 MPC, {steps} steps (record={args.record})")
    fig.tight_layout()
    fig.savefig(args.out / "soak.png", dpi=110)
    plt.close(fig)

    print(json.dumps(summary, indent=2))
    print(
        f"memory ({mem_key}) first/last decile median: {first_mem:.2f} / {last_mem:.2f} MB -> "
        f"{'flat' if mem_flat else 'GROWING'}; RSS {first_rss:.1f} / {last_rss:.1f} MB"
    )
    print(
        f"step time first/last decile median: {first_t:.0f} / {last_t:.0f} µs, p99 "
        f"{p99_first:.0f} / {p99_last:.0f} µs -> {'flat' if time_flat else 'GROWING'}"
    )
    return 0 if (mem_flat and rss_flat and time_flat) else 1


if __name__ == "__main__":
    sys.exit(main())
