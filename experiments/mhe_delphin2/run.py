"""Delphin2: moving horizon estimation with the surface constraint (depth ≥ 0) against the EKF.

The nonlinear plant (thruster lag, quadratic drag, the surface: it cannot rise above Z = 0) runs
a dive from the surface and back, with noisy depth and pitch sensors and a thrust offset (each
thruster delivers ``OFFSET`` N less than demanded). Every estimator sees the same measurements
and demanded thrusts and uses the controller's model with an input disturbance (the offset-free
NMPC's default for Delphin2): the EKF, and the MHE (window 2 s, Z ≥ 0) solved by IPOPT, by
Gauss–Newton SQP and by RTI. Reported per estimator: RMS error of the state estimate (Z, Ż, θ,
θ̇), of the thrust-offset estimate while submerged, the largest violation of the surface bound by
the depth estimate, the CPU time per update. A closed loop — the NMPC (RTI) with the EKF or with
the MHE as its estimator, set-points just below the surface — checks the estimator hook.
"""
# ruff: noqa: E402  (the thread limits below must be set before numpy is imported)

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import time
from pathlib import Path

import casadi as ca
import numpy as np

from mpc_casadi.delphin2.model import delphin2_model
from mpc_casadi.delphin2.nmpc_study import ControllerSpec, delphin2_nmpc
from mpc_casadi.delphin2.presets import CONTROL_PERIOD, tank_simulator
from mpc_casadi.estimation.ekf import DisturbanceEKF
from mpc_casadi.estimation.mhe import MovingHorizonEstimator
from mpc_casadi.estimation.mhe_settings import MHESettings

OFFSET = np.array([-0.3, -0.3])  # thrust delivered minus thrust demanded [N]
WINDOW = 20  # 2 s
SURFACE = ([0.0, -np.inf, -np.inf, -np.inf, -np.inf, -np.inf], np.inf)
X0 = np.r_[0.0, 0.0, 0.0, 0.0, 0.7, 0.7]
CONTENDERS = ("toolkit-ekf", "toolkit-mhe-ipopt", "toolkit-mhe-sqp", "toolkit-mhe-rti")


def thrust_demand(t: float) -> np.ndarray:
    """Floor thrust at the surface, a dive (3.2 N front, 2.8 N rear), the floor again."""
    if 10.0 <= t < 40.0:
        return np.array([3.2, 2.8])
    return np.array([0.7, 0.7])


def record(duration: float, depth_noise: float, pitch_noise_deg: float, seed: int) -> dict:
    """One plant run: true states, measurements and demanded thrusts."""
    sim = tank_simulator(None, depth_noise=depth_noise, pitch_noise_deg=pitch_noise_deg,
                         seed=seed)
    sim.reset(X0)
    steps = round(duration / CONTROL_PERIOD)
    X, Y, U = [], [], []
    y = sim.measure()
    for k in range(steps):
        X.append(sim.x.copy())
        Y.append(y)
        u = thrust_demand(k * CONTROL_PERIOD)
        U.append(u)
        y = sim.make_step(u + OFFSET)
    return {"X": np.array(X), "Y": np.array(Y), "U": np.array(U)}


def estimators(depth_noise: float, pitch_noise_deg: float) -> dict[str, object]:
    model = delphin2_model(None, thruster_lag=True)
    R = np.diag([depth_noise**2, np.deg2rad(pitch_noise_deg) ** 2])
    Q = np.r_[np.full(6, 1e-6), np.full(2, 1e-4)]
    kw = {"Q": Q, "R": R, "x0": X0}
    ests: dict[str, object] = {"toolkit-ekf": DisturbanceEKF(model, CONTROL_PERIOD, "input", **kw)}
    for solver in ("ipopt", "sqp", "rti"):
        ests[f"toolkit-mhe-{solver}"] = MovingHorizonEstimator(
            model, CONTROL_PERIOD, "input", settings=MHESettings(window=WINDOW, solver=solver),
            state_bounds=SURFACE, **kw,
        )
    return ests


def estimate_all(ests: dict, data: dict) -> dict[str, tuple[np.ndarray, list[float]]]:
    """Every estimator over the same data, interleaved sample by sample (CPU time per update)."""
    out: dict[str, tuple[list, list]] = {name: ([], []) for name in ests}
    for est in ests.values():
        est.reset()
    Y, U = data["Y"], data["U"]
    for k in range(Y.shape[0]):
        for name, est in ests.items():
            t0 = time.process_time()
            if k:
                est.predict(U[k - 1])
            z = est.correct(Y[k])
            out[name][1].append(time.process_time() - t0)
            out[name][0].append(z)
    return {name: (np.array(Z), times) for name, (Z, times) in out.items()}


def metrics(Z: np.ndarray, data: dict) -> dict:
    X = data["X"]
    t = np.arange(X.shape[0]) * CONTROL_PERIOD
    sub = (t >= 20.0) & (t < 40.0)  # submerged, after the dive has started
    err = Z[:, :4] - X[:, :4]
    return {
        "rms_Z_m": float(np.sqrt(np.mean(err[:, 0] ** 2))),
        "rms_Zdot_m_s": float(np.sqrt(np.mean(err[:, 1] ** 2))),
        "rms_theta_deg": float(np.rad2deg(np.sqrt(np.mean(err[:, 2] ** 2)))),
        "rms_state": float(np.sqrt(np.mean(err**2))),
        "rms_offset_N": float(np.sqrt(np.mean((Z[sub, 6:] - OFFSET) ** 2))),
        "max_violation_m": float(max(0.0, -Z[:, 0].min())),
        "rms_Z_at_surface_m": float(np.sqrt(np.mean(err[X[:, 0] == 0.0, 0] ** 2))),
    }


def estimation_experiment(quick: bool) -> list[dict]:
    cases = [(0.01, 0.2)] if quick else [(0.01, 0.2), (0.03, 0.6)]
    seeds = [0] if quick else [0, 1, 2]
    duration = 70.0
    rows = []
    for depth_noise, pitch_noise in cases:
        ests = estimators(depth_noise, pitch_noise)  # reset before each run
        for seed in seeds:
            data = record(duration, depth_noise, pitch_noise, seed)
            if seed == seeds[0]:
                for est in ests.values():  # untimed warm-up: builds every window's solver
                    est.reset()
                    for k in range(WINDOW + 2):
                        if k:
                            est.predict(data["U"][k - 1])
                        est.correct(data["Y"][k])
            results = estimate_all(ests, data)
            for name in CONTENDERS:
                Z, times = results[name]
                row = {"contender": name, "depth_noise_m": depth_noise,
                       "pitch_noise_deg": pitch_noise, "seed": seed, **metrics(Z, data),
                       "step_ms_median": 1e3 * float(np.median(times)),
                       "step_ms_p95": 1e3 * float(np.percentile(times, 95))}
                if name != "toolkit-ekf":
                    row["fallbacks"] = ests[name].counters["prediction"]
                rows.append(row)
    return rows


def closed_loop(quick: bool) -> list[dict]:
    """NMPC (RTI, Np = 50, Nc = 8, R̄ = 1.25) with the EKF or the MHE, set-points 0.4 m, 0.05 m."""
    duration = 40.0 if quick else 80.0
    steps = round(duration / CONTROL_PERIOD)
    model = delphin2_model(None, thruster_lag=True)
    R = np.diag([0.01**2, np.deg2rad(0.2) ** 2])
    Q = np.r_[np.full(6, 1e-6), np.full(2, 1e-4)]
    rows = []
    for name in ("toolkit-ekf", "toolkit-mhe-rti"):
        if name == "toolkit-ekf":
            est = DisturbanceEKF(model, CONTROL_PERIOD, "input", Q=Q, R=R, x0=X0)
        else:
            est = MovingHorizonEstimator(model, CONTROL_PERIOD, "input", Q=Q, R=R, x0=X0,
                                         settings=MHESettings(window=WINDOW, solver="rti"),
                                         state_bounds=SURFACE)
        ctrl = delphin2_nmpc(ControllerSpec("nmpc", 50, 8, 1.25, solver="rti"),
                             u0=np.array([0.7, 0.7]), x0=X0, estimator=est, record=False)
        sim = tank_simulator(None, depth_noise=0.01, pitch_noise_deg=0.2, seed=0)
        sim.reset(X0)
        y = sim.measure()
        Xs, Zs, Rs, times = [], [], [], []
        for k in range(steps):
            t = k * CONTROL_PERIOD
            r = np.array([0.4 if t < duration / 2 else 0.05, 0.0])
            t0 = time.process_time()
            u = ctrl.make_step(y, r)
            times.append(time.process_time() - t0)
            Zs.append(ctrl.x_hat.copy())
            Rs.append(r)
            y = sim.make_step(u + OFFSET)
            Xs.append(sim.x.copy())
        X, Zh, Rr = np.array(Xs), np.array(Zs), np.array(Rs)
        tail = np.arange(steps) * CONTROL_PERIOD >= duration - 10.0
        rows.append({
            "estimator": name,
            "depth_rms_m": float(np.sqrt(np.mean((X[:, 0] - Rr[:, 0]) ** 2))),
            "final_offset_m": float(np.mean(X[tail, 0] - Rr[tail, 0])),
            "min_depth_estimate_m": float(Zh[:, 0].min()),
            "step_ms_median": 1e3 * float(np.median(times)),
        })
    return rows


def _summarise(rows: list[dict]) -> list[dict]:
    """Median over seeds per (contender, noise)."""
    keys = sorted({(r["contender"], r["depth_noise_m"], r["pitch_noise_deg"]) for r in rows},
                  key=lambda k: (k[1], CONTENDERS.index(k[0])))
    out = []
    for name, dn, pn in keys:
        sel = [r for r in rows if (r["contender"], r["depth_noise_m"], r["pitch_noise_deg"])
               == (name, dn, pn)]
        agg = {"contender": name, "depth_noise_m": dn, "pitch_noise_deg": pn, "runs": len(sel)}
        for key in ("rms_Z_m", "rms_Zdot_m_s", "rms_theta_deg", "rms_offset_N",
                    "rms_Z_at_surface_m", "max_violation_m", "step_ms_median"):
            agg[key] = float(np.median([r[key] for r in sel]))
        out.append(agg)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one noise level, one seed")
    parser.add_argument("--out", type=Path, default=Path("results/mhe_delphin2"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    rows = estimation_experiment(args.quick)
    summary = _summarise(rows)
    loop = closed_loop(args.quick)
    meta = {"casadi": ca.__version__, "python": platform.python_version(),
            "load_1min": round(load, 2), "quick": args.quick}
    (args.out / "estimation.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    (args.out / "summary.json").write_text(
        json.dumps({"meta": meta, "summary": summary, "closed_loop": loop}, indent=1))
    cols = ("contender", "depth_noise_m", "rms_Z_m", "rms_Zdot_m_s", "rms_theta_deg",
            "rms_offset_N", "rms_Z_at_surface_m", "max_violation_m", "step_ms_median")
    print(" | ".join(cols))
    for r in summary:
        print(" | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols))
    print()
    for r in loop:
        print(" | ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                         for k, v in r.items()))
    print(f"\nmeta: {meta}")


if __name__ == "__main__":
    main()
