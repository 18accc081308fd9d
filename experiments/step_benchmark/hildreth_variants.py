"""Hildreth settings beyond the paper: sweeps, exactness and time on three problem families.

Families: the 60-QP test set (each QP solved cold), the Delphin2 constrained dive replayed
through the controller (600 steps, 64 rows), and a double integrator whose set-point lies above
a soft output limit (100 steps; the ill-conditioned dual that makes plain Hildreth hit its cap).
DAQP (native backend) is the exact peer. Times: time.perf_counter around each solve/step,
variants interleaved per repeat, medians over repeats.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mpc_casadi.core.constraints import InputConstraints, SoftOutputConstraints
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.delphin2.scenarios import constrained_dive
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.crossval import BackendSpec
from mpc_casadi.qp.solvers import make_backend
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.qp.testsets import load_testset
from mpc_casadi.sim.closed_loop import run_closed_loop

VARIANTS: dict[str, tuple[str, HildrethSettings | None]] = {
    "paper": ("hildreth", HildrethSettings.paper()),
    "accurate": ("hildreth", HildrethSettings()),
    "omega=1.5": ("hildreth", HildrethSettings(omega=1.5)),
    "finish (after 3)": ("hildreth", HildrethSettings(finish=True)),
    "finish (after 1) = fast()": ("hildreth", HildrethSettings.fast()),
    "finish (after 1), omega=1.5": ("hildreth", HildrethSettings(finish=True, finish_after=1,
                                                                 omega=1.5)),
    "daqp": ("daqp", None),
}


def soft_double_integrator(backend: str, settings) -> MPCController:
    """Double integrator, |u| ≤ 1, |Δu| ≤ 0.5, soft y ≤ 1 (penalty 1e4), set-point 1.2."""
    dt = 0.1
    plant = LinearModel(np.array([[1.0, dt], [0.0, 1.0]]), np.array([[dt * dt / 2], [dt]]),
                        np.array([[1.0, 0.0]]), dt=dt)
    return MPCController(
        plant, MPCSettings(Np=30, Nc=5, du_weight=0.1),
        InputConstraints([-1.0], [1.0], [-0.5], [0.5]), backend=backend,
        backend_settings=settings, output_constraints=SoftOutputConstraints([-np.inf], [1.0]),
    )


def run_double_integrator(ctrl, steps=100):
    A, B, C = ctrl.plant.A, ctrl.plant.B, ctrl.plant.C
    x = np.zeros(2)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        u = ctrl.make_step(C @ x, np.array([1.2]))
        times.append(time.perf_counter() - t0)
        x = A @ x + B @ u
    return np.array(times), ctrl.log


def stats(iters, times, solved, u=None, u_ref=None):
    out = {
        "median_sweeps": float(np.median(iters)),
        "max_sweeps": int(np.max(iters)),
        "median_us": float(np.median(times) * 1e6),
        "max_us": float(np.max(times) * 1e6),
        "solved": int(solved),
    }
    if u is not None:
        out["max_du_vs_daqp"] = float(np.max(np.abs(np.asarray(u) - np.asarray(u_ref))))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    out: dict[str, dict] = {"testset": {}, "dive_active": {}, "soft_double_integrator": {}}

    # 1. the 60-QP test set, cold solves
    qps = load_testset()
    t_qp = {k: np.zeros((args.repeats, len(qps))) for k in VARIANTS}
    res_qp: dict[str, list] = {}
    for rep in tqdm(range(args.repeats), desc="test set"):
        for label, (backend, s) in VARIANTS.items():
            sols = []
            for j, p in enumerate(qps.values()):
                b = make_backend(backend, p, s)
                t0 = time.perf_counter()
                sols.append(b.solve())
                t_qp[label][rep, j] = time.perf_counter() - t0
            res_qp[label] = sols
    for label in VARIANTS:
        sols = res_qp[label]
        out["testset"][label] = stats([s.iterations for s in sols],
                                      np.median(t_qp[label], axis=0),
                                      sum(s.is_solved for s in sols))

    # 2. constrained dive, replayed; statistics over the steps where the QP needed sweeps
    sc = constrained_dive()
    ref = sc.make_controller(BackendSpec("hildreth", "hildreth", HildrethSettings()))
    run = run_closed_loop(ref, sc.make_simulator(), sc.setpoint, sc.steps, events=sc.events)
    ys, rs, active = run.y_meas, run.r, run.iterations > 0
    ctrls = {k: sc.make_controller(BackendSpec(k, b, s if s is not None else None))
             for k, (b, s) in VARIANTS.items()}
    t_dive = {k: np.zeros((args.repeats, len(ys))) for k in VARIANTS}
    for rep in tqdm(range(args.repeats), desc="dive"):
        for label, c in ctrls.items():
            c.reset()
            for j, (y, r) in enumerate(zip(ys, rs, strict=True)):
                t0 = time.perf_counter()
                c.make_step(y, r)
                t_dive[label][rep, j] = time.perf_counter() - t0
    u_ref = np.array([rec.u for rec in ctrls["daqp"].log])
    for label, c in ctrls.items():
        it = np.array([rec.iterations for rec in c.log])
        st = [rec.status.value for rec in c.log]
        out["dive_active"][label] = stats(
            it[active], np.median(t_dive[label], axis=0)[active],
            sum(s == "solved" for s, a in zip(st, active, strict=True) if a),
            [rec.u for rec in c.log], u_ref,
        )

    # 3. soft-constrained double integrator (closed loop, 100 steps)
    t_di = {k: np.zeros((args.repeats, 100)) for k in VARIANTS}
    logs = {}
    for rep in tqdm(range(args.repeats), desc="soft double integrator"):
        for label, (backend, s) in VARIANTS.items():
            t_di[label][rep], logs[label] = run_double_integrator(
                soft_double_integrator(backend, s)
            )
    u_ref = [rec.u for rec in logs["daqp"]]
    for label, log in logs.items():
        entry = stats([r.iterations for r in log], np.median(t_di[label], axis=0),
                      sum(r.status.value == "solved" for r in log), [r.u for r in log], u_ref)
        entry["budget_overruns"] = sum(r.budget_overrun for r in log)
        out["soft_double_integrator"][label] = entry

    for fam, rows in out.items():
        print(f"\n{fam}:")
        print(f"  {'variant':30s} {'med sweeps':>10s} {'max':>6s} {'med µs':>9s} {'max µs':>10s}"
              f" {'solved':>7s} {'max|Δu| vs daqp':>16s}")
        for label, r in rows.items():
            du = r.get("max_du_vs_daqp")
            print(f"  {label:30s} {r['median_sweeps']:10.1f} {r['max_sweeps']:6d} "
                  f"{r['median_us']:9.1f} {r['max_us']:10.1f} {r['solved']:7d} "
                  f"{'' if du is None else f'{du:16.2e}'}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "hildreth_variants.json").write_text(json.dumps(out, indent=2))
    print(f"\nwrote {args.out / 'hildreth_variants.json'}")


if __name__ == "__main__":
    main()
