"""Nonlinear MPC of the Delphin2 AUV against the paper's linear MPC: four experiments.

1. the paper's tank test (surface → 1 m), NMPC (RTI) vs the study's linear MPC, same Np, Nc, R̄;
2. depth 1 → 3 m with pitch demands of ±30° (outside the linear model's range);
3. plant model errors: buoyancy ±50 %, heave mass ±20 %, thruster lag ×2;
4. timing, interleaved in one run: RTI (feedback, preparation), SQP, IPOPT, do-mpc.

Writes tables (CSV, JSON), figures and ``summary.txt`` into ``--out``.
"""
# ruff: noqa: E402  (the thread limits below must be set before numpy is imported)

from __future__ import annotations

import os

# One BLAS/OpenMP thread for every contender alike (set before numpy is imported): on the
# shared 2-core machine a multithreaded OpenBLAS turned one small QP set-up from 0.14 ms into
# 54 ms. An explicit setting in the environment is kept.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mpc_casadi.delphin2.nmpc_study import (
    PAPER_TANK_TEST,
    ControllerSpec,
    NMPCTankConfig,
    format_rows,
    goal_summary,
    model_error_tests,
    pitch_manoeuvre,
    plot_comparison,
    run_tank_comparison,
    run_tank_test,
    write_rows,
)
from mpc_casadi.delphin2.presets import CONTROL_PERIOD, ONBOARD_LIMITS

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
import dompc_peer  # the experiment's own helper module


# --------------------------------------------------------------------------- experiment 2
def experiment_pitch(out: Path, quick: bool, lines: list[str]) -> list[dict]:
    test = pitch_manoeuvre(30.0 if quick else 60.0)
    cases = [(50, 1.25)] if quick else [(50, 1.25), (100, 3.8725)]
    specs = []
    for n, r in cases:
        specs += [
            ControllerSpec("linear", n, 8, r, constrained_moves=1),
            ControllerSpec("linear", n, 8, r, constrained_moves=None),
            ControllerSpec("nmpc", n, 8, r, solver="rti"),
        ]
        if n == 50:
            specs.append(ControllerSpec("nmpc", n, 8, r, solver="rti", shooting_dt=0.2))
    rows, runs = [], {}
    for spec in tqdm(specs, desc="exp 2: ±30° pitch", unit="run"):
        row, res = run_tank_test(spec, test)
        rows.append(row)
        if (spec.Np, spec.r) == cases[0] and not (
            spec.kind == "linear" and spec.constrained_moves is None
        ):
            runs[spec.label] = res
    write_rows(rows, out, "pitch_manoeuvre", config=asdict(test))
    plot_comparison(
        runs,
        out / "pitch_manoeuvre.png",
        title="Depth 1 → 3 m with pitch demands +30°, −30°, 0° (nonlinear plant)",
    )
    cols = ("controller", "depth_rms_m", "pitch_rms_deg", "max_abs_pitch_deg", "overshoot_pct",
            "offset_m", "at_limit_pct", "limit_violations", "solved_pct")
    lines += ["", "## Experiment 2: depth 1 → 3 m, pitch +30°/−30°/0°", format_rows(rows, cols)]
    return rows


# --------------------------------------------------------------------------- experiment 3
def experiment_model_errors(out: Path, quick: bool, lines: list[str]) -> list[dict]:
    base = replace(PAPER_TANK_TEST, duration=40.0 if quick else 60.0)
    tests = model_error_tests(base)
    if quick:
        tests = tests[:2]
    specs = [
        ControllerSpec("linear", 50, 8, 1.25, constrained_moves=1),
        ControllerSpec("nmpc", 50, 8, 1.25, solver="rti", shooting_dt=0.2),
        ControllerSpec("nmpc", 50, 8, 1.25, solver="rti", shooting_dt=0.2, estimator="output"),
    ]
    if not quick:
        specs += [
            ControllerSpec("linear", 100, 8, 3.8725, constrained_moves=1),
            ControllerSpec("nmpc", 100, 8, 3.8725, solver="rti"),
        ]
    rows = []
    jobs = [(t, s) for t in tests for s in specs]
    for test, spec in tqdm(jobs, desc="exp 3: model errors", unit="run"):
        rows.append(run_tank_test(spec, test)[0])
    write_rows(rows, out, "model_errors", config={"duration_s": base.duration})
    cols = ("test", "controller", "overshoot_pct", "settling_s", "offset_m", "final_depth_m",
            "final_pitch_deg", "at_limit_pct", "limit_violations")
    lines += ["", "## Experiment 3: plant model errors (controllers keep the nominal model)",
              format_rows(rows, cols)]
    return rows


# --------------------------------------------------------------------------- experiment 4
class DoMPCLoop:
    """do-mpc's optimizer behind the same estimator as the NMPC (an input-disturbance EKF)."""

    def __init__(self, spec: ControllerSpec, x0: np.ndarray, u0: np.ndarray) -> None:
        from mpc_casadi.delphin2 import delphin2_model
        from mpc_casadi.nmpc import DisturbanceEKF

        model = delphin2_model(thruster_lag=True)
        self.peer = dompc_peer.DoMPCPeer(
            model, CONTROL_PERIOD, spec.Np, output_weight=1.0, du_weight=spec.r,
            constraints=ONBOARD_LIMITS, disturbance=spec.estimator,
        )
        self.ekf = DisturbanceEKF(model, CONTROL_PERIOD, spec.estimator, x0=x0)
        self.u = np.asarray(u0, dtype=float).copy()
        self.solve_time = 0.0

    def make_step(self, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        self.ekf.correct(np.asarray(y, dtype=float))
        u, self.solve_time = self.peer.solve(self.ekf.x_hat, self.u, r, self.ekf.d_hat)
        u = ONBOARD_LIMITS.clamp(self.u, u - self.u)
        self.ekf.predict(u)
        self.u = u
        return u


def _fast_backend() -> str:
    """daqp when installed (fastest dense active-set backend here), else proxqp (core)."""
    from mpc_casadi.qp.solvers import available_backends

    return "qpsolvers:daqp" if "qpsolvers:daqp" in available_backends() else "proxqp"


def _contenders(names, spec_kw: dict, test) -> dict:
    x0, u0 = test.initial_state(), test.initial_input()
    ctrls = {}
    for name in names:
        if name == "do-mpc":
            ctrls[name] = DoMPCLoop(ControllerSpec("nmpc", **spec_kw), x0, u0)
        else:
            spec = ControllerSpec("nmpc", solver=name, **spec_kw)
            ctrls[name] = spec.build(u0=u0, x0=x0)
    return ctrls


def _lockstep(names, spec_kw: dict, test, repeats: int, desc: str):
    """Closed loops of every contender stepped together; per-step order rotated.

    Returns the per-repeat timing samples, and the depth, inputs and statuses of the first
    repeat (every repeat uses the same plant and noise, so the runs are comparable).
    """
    samples: dict[str, list[list[float]]] = {}
    first = None
    for rep in range(repeats):
        ctrls = _contenders(names, spec_kw, test)
        sims = {name: test.simulator() for name in ctrls}
        ys = {name: sims[name].measure() for name in ctrls}
        rec: dict[str, list[float]] = {}
        z = {name: [] for name in names}
        uu = {name: [] for name in names}
        st = {name: {} for name in names}
        for k in tqdm(range(test.steps), desc=f"{desc} {rep + 1}/{repeats}", unit="step"):
            r = test.setpoint(k * CONTROL_PERIOD)
            order = names[k % len(names):] + names[: k % len(names)]
            for name in order:
                ctrl = ctrls[name]
                z[name].append(sims[name].x[0])
                c0, w0 = time.process_time(), time.perf_counter()
                u = ctrl.make_step(ys[name], r)
                w1, c1 = time.perf_counter(), time.process_time()
                rec.setdefault(f"{name} step wall", []).append(w1 - w0)
                rec.setdefault(f"{name} step cpu", []).append(c1 - c0)
                uu[name].append(u.copy())
                if name == "do-mpc":
                    rec.setdefault("do-mpc make_step wall", []).append(ctrl.solve_time)
                    s = ctrl.peer.last_status
                else:
                    log = ctrl.log[-1]
                    if name == "rti":
                        rec.setdefault("rti feedback wall", []).append(log.feedback_time)
                        rec.setdefault("rti prep wall", []).append(log.prep_time)
                    s = log.status.value
                st[name][s] = st[name].get(s, 0) + 1
                ys[name] = sims[name].make_step(u)
        for key, vals in rec.items():
            samples.setdefault(key, []).append(vals)
        if first is None:
            first = ({n: np.asarray(v) for n, v in z.items()},
                     {n: np.asarray(v) for n, v in uu.items()}, st)
    return samples, first


def _timing_problem(title, names, spec_kw, test, repeats, desc, lines) -> dict:
    samples, (depth, inputs, statuses) = _lockstep(names, spec_kw, test, repeats, desc)
    stats = {}
    for key, reps in samples.items():
        med = [float(np.median(v)) for v in reps]
        p95 = [float(np.percentile(v, 95)) for v in reps]
        stats[key] = {"median_ms": 1e3 * float(np.median(med)),
                      "p95_ms": 1e3 * float(np.median(p95)),
                      "median_ms_per_repeat": [1e3 * m for m in med]}
    ref = "ipopt"
    dz = {n: float(np.max(np.abs(depth[n] - depth[ref]))) for n in depth}
    du = {n: float(np.max(np.abs(inputs[n] - inputs[ref]))) for n in inputs}
    med = {k: v["median_ms"] for k, v in stats.items()}
    ratios = {}
    for name in ("sqp", "ipopt", "do-mpc"):
        if f"{name} step cpu" in med:
            ratios[f"{name} / rti, step CPU"] = med[f"{name} step cpu"] / med["rti step cpu"]
            ratios[f"{name} / rti, step wall"] = med[f"{name} step wall"] / med["rti step wall"]
            ratios[f"{name} step wall / rti feedback wall"] = (
                med[f"{name} step wall"] / med["rti feedback wall"]
            )
    result = {"problem": {**spec_kw, "backend": spec_kw.get("backend"),
                          "duration_s": test.duration, "steps": test.steps},
              "contenders": list(names), "repeats": repeats, "stats": stats, "ratios": ratios,
              "max_depth_diff_vs_ipopt_m": dz, "max_input_diff_vs_ipopt_N": du,
              "statuses": statuses}
    lines += ["", f"### {title}", f"  {repeats} repeats × {test.steps} steps, contenders "
              f"interleaved (order rotated each step); medians over repeats of per-run medians;",
              "  'step' = make_step incl. estimator, timed around the call (CPU = process time, "
              "robust to the shared machine's preemption); do-mpc make_step = optimizer only"]
    for key, s in stats.items():
        lines.append(f"  {key:22s} median {s['median_ms']:9.3f} ms   p95 {s['p95_ms']:9.3f} ms")
    for key, v in ratios.items():
        lines.append(f"  {key:38s} {v:8.1f}×")
    for n in dz:
        lines.append(f"  closed loop {n:7s}: max |Z − Z_ipopt| = {100 * dz[n]:.3f} cm, "
                     f"max |u − u_ipopt| = {du[n]:.4f} N, statuses {statuses[n]}")
    return result


def experiment_timing(out: Path, quick: bool, repeats: int, lines: list[str]) -> dict:
    """Two problems: A, the experiment-1 NMPC (Nc = 8); B, every move free (do-mpc's form)."""
    backend = _fast_backend()
    with_dompc = dompc_peer.available()
    if not with_dompc:
        print(f"exp 4: do-mpc skipped — {dompc_peer.INSTALL_HINT}", file=sys.stderr)
    lines += ["", "## Experiment 4: timing (wall clock and CPU, this machine, same process)"]
    test_a = replace(PAPER_TANK_TEST, duration=20.0 if quick else 60.0)
    test_b = replace(PAPER_TANK_TEST, duration=10.0 if quick else 20.0)
    kw_a = {"Np": 50, "Nc": 8, "r": 1.25, "backend": backend}
    kw_b = {"Np": 50, "Nc": None, "r": 1.25, "backend": backend}
    res_a = _timing_problem(
        f"A: Np = 50, Nc = 8, R̄ = 1.25·I, limits on every move, QP backend {backend}",
        ["rti", "sqp", "ipopt"], kw_a, test_a, repeats, "exp 4A", lines,
    )
    names_b = ["rti", "ipopt"] + (["do-mpc"] if with_dompc else [])
    res_b = _timing_problem(
        f"B: Np = 50, every move free (Nc = N, as do-mpc), R̄ = 1.25·I, backend {backend}",
        names_b, kw_b, test_b, repeats, "exp 4B", lines,
    )
    if with_dompc:
        lines.append(f"  do-mpc {dompc_peer.version()}: {dompc_peer.SETTINGS}")
    else:
        lines.append(f"  do-mpc skipped: {dompc_peer.INSTALL_HINT}")
    result = {"A": res_a, "B": res_b, "machine": platform.platform(),
              "do_mpc_version": dompc_peer.version() if with_dompc else None,
              "do_mpc_settings": dompc_peer.SETTINGS if with_dompc else None}
    (out / "timing.json").write_text(json.dumps(result, indent=2))
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--quick", action="store_true", help="short version (about a minute)")
    ap.add_argument("--only", default="1,2,3,4", help="experiments to run, e.g. 1,4")
    ap.add_argument("--repeats", type=int, default=None, help="timing repeats (default 2, quick 1)")
    args = ap.parse_args(argv)
    which = {int(s) for s in args.only.split(",") if s.strip()}
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# NMPC vs linear MPC, Delphin2 ({'quick' if args.quick else 'full'} run)"]
    t0 = time.perf_counter()
    if 1 in which:
        cfg = NMPCTankConfig.quick() if args.quick else NMPCTankConfig()
        res = run_tank_comparison(cfg, out)
        lines += ["", "## Experiment 1: the paper's tank test (surface → 1 m)",
                  format_rows(res.rows), "", goal_summary(res.rows)]
    if 2 in which:
        experiment_pitch(out, args.quick, lines)
    if 3 in which:
        experiment_model_errors(out, args.quick, lines)
    if 4 in which:
        repeats = args.repeats or (1 if args.quick else 2)
        experiment_timing(out, args.quick, repeats, lines)
    lines += ["", f"total wall time {time.perf_counter() - t0:.0f} s"]
    text = "\n".join(lines)
    print(text)
    (out / "summary.txt").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

