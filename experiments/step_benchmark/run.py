"""Per-step cost of the Python controller: Np independence, backends, peers (one run, ratios)."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import qpsolvers
from tqdm import tqdm

from mpc_casadi.closed_loop import run_closed_loop
from mpc_casadi.crossval import BackendSpec
from mpc_casadi.models.delphin2_mpc import ONBOARD, PAPER_FIG2, delphin2_controller, tank_simulator
from mpc_casadi.quiet import c_stdout_silenced
from mpc_casadi.solvers.hildreth import HildrethSettings
from mpc_casadi.solvers.osqp_ import OSQPSettings


def record(tuning, steps):
    """Closed-loop measurements and set-points to replay (the same inputs for every variant)."""
    ctrl = delphin2_controller(tuning)
    run = run_closed_loop(ctrl, tank_simulator(seed=0, u0=ctrl.u), [1.0, 0.0], steps)
    return run.y_meas, run.r


def time_steps(step, ys, rs, repeats):
    """Median over ``repeats`` passes of the per-step median time of ``step(y, r)``."""
    per_pass = []
    for _ in range(repeats):
        reset = getattr(step, "reset", None)
        if reset is not None:
            reset()
        times = np.empty(len(ys))
        for k, (y, r) in enumerate(zip(ys, rs, strict=True)):
            t0 = time.perf_counter()
            step(y, r)
            times[k] = time.perf_counter() - t0
        per_pass.append(np.median(times))
    return float(np.median(per_pass))


class ControllerStep:
    """``make_step`` of a toolkit controller."""

    def __init__(self, ctrl):
        self.ctrl = ctrl

    def reset(self):
        self.ctrl.reset()

    def __call__(self, y, r):
        return self.ctrl.make_step(y, r)


class _PeerStep:
    """Shared part of the hand-written peer steps: the controller's observer, limits, state."""

    def __init__(self, ctrl):
        self.c = ctrl
        f = ctrl.formulation
        self.f = f
        self.M, self.g0, self.Gam = f.constraints.M, f.constraints.gamma0, f.constraints.Gamma
        self.lim = ctrl.constraints
        self.reset()

    def reset(self):
        self.c.observer.reset()
        self.u = self.c.initial_input

    def apply(self, du):
        """Clamp the first move to the limits, feed the observer, keep the input."""
        nu = self.u.shape[0]
        u = self.lim.clamp(self.u, du[:nu] if du is not None else np.zeros(nu))
        self.c.observer.predict(u - self.u)
        self.u = u
        return u


class DaqpPeerStep(_PeerStep):
    """The same step written directly against qpsolvers + DAQP: no toolkit verification, no log."""

    def __call__(self, y, r):
        x = self.c.observer.make_step(y)
        q = self.f.Fq @ x - self.f.Rq @ r
        h = self.g0 + self.Gam @ self.u
        return self.apply(qpsolvers.solve_qp(self.f.E, q, self.M, h, solver="daqp"))


class OnboardStyleStep(_PeerStep):
    """The step as the onboard Python code does it: E inverted, H formed, Hildreth in loops.

    Per step: ``E⁻¹`` by ``np.linalg.inv``, ``ΦᵀF x``, the unconstrained ΔU, and when a
    constraint is violated ``H = M E⁻¹ Mᵀ`` and Hildreth's element loops (30 sweeps,
    Δλ² < 1e-7), as in Wang's book code that the vehicle software followed.
    """

    def __call__(self, y, r):
        x = self.c.observer.make_step(y)
        Phi, F = self.f.Phi, self.f.F
        E = Phi.T @ Phi + np.diag(self.f.Rbar)
        Einv = np.linalg.inv(E)
        PhiT_F = Phi.T @ F
        Rs = PhiT_F[:, -self.f.plant.ny :]
        Fvec = -(Rs @ r - PhiT_F @ x)
        du = -Einv @ Fvec
        gamma = self.g0 + self.Gam @ self.u
        M = self.M
        if np.any(M @ du > gamma):
            H = M @ Einv @ M.T
            K = M @ Einv @ Fvec + gamma
            n = K.shape[0]
            lam = np.zeros(n)
            for _ in range(30):
                lam_p = lam.copy()
                for i in range(n):
                    w = H[i, :] @ lam - H[i, i] * lam[i] + K[i]
                    lam[i] = max(0.0, -w / H[i, i])
                if (lam - lam_p) @ (lam - lam_p) < 10e-8:
                    break
            du = -Einv @ (Fvec + M.T @ lam)
        return self.apply(du)


class OsqpFromScratchStep(_PeerStep):
    """OSQP set up from scratch at every step (the peer of the toolkit's update + warm start)."""

    def __init__(self, ctrl, settings):
        import osqp
        import scipy.sparse as sp

        super().__init__(ctrl)
        self.osqp = osqp
        self.P = sp.csc_matrix(np.triu(self.f.E))
        self.A = sp.csc_matrix(self.M)
        self.kw = settings.native()
        self.kw["warm_starting"] = False

    def __call__(self, y, r):
        x = self.c.observer.make_step(y)
        q = self.f.Fq @ x - self.f.Rq @ r
        h = self.g0 + self.Gam @ self.u
        s = self.osqp.OSQP()
        s.setup(self.P, q, self.A, np.full(h.shape, -np.inf), h, **self.kw)
        return self.apply(s.solve().x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    out: dict[str, object] = {}

    # 1. Np independence (onboard-style controller, default Hildreth settings)
    ys, rs = record(ONBOARD, args.steps)
    horizons = (25, 50, 100, 200, 400)
    np_times = {}
    for n in tqdm(horizons, desc="Np sweep"):
        ctrl = delphin2_controller(replace(ONBOARD, Np=n), backend_settings=HildrethSettings())
        np_times[n] = time_steps(ControllerStep(ctrl), ys, rs, args.repeats)
    out["np_sweep_us"] = {n: t * 1e6 for n, t in np_times.items()}
    out["np_ratio_400_over_25"] = np_times[400] / np_times[25]

    # 2. Backends and peers on the paper's Fig. 2 controller
    ys, rs = record(PAPER_FIG2, args.steps)
    specs = [
        BackendSpec("hildreth", "hildreth", HildrethSettings()),
        BackendSpec("hildreth[paper]", "hildreth", HildrethSettings.paper()),
        BackendSpec("osqp", "osqp"),
        BackendSpec("proxqp", "proxqp"),
        BackendSpec("qpsolvers:daqp", "qpsolvers:daqp"),
        BackendSpec("qpsolvers:quadprog", "qpsolvers:quadprog"),
    ]
    steps: dict[str, object] = {}
    for spec in specs:
        ctrl = delphin2_controller(
            replace(PAPER_FIG2, backend=spec.name), backend_settings=spec.settings
        )
        steps[spec.label] = ControllerStep(ctrl)
    base = delphin2_controller(PAPER_FIG2)
    steps["peer: DAQP via qpsolvers (bare step)"] = DaqpPeerStep(delphin2_controller(PAPER_FIG2))
    steps["peer: onboard style (inv(E) each step)"] = OnboardStyleStep(base)
    steps["peer: OSQP set up every step"] = OsqpFromScratchStep(
        delphin2_controller(PAPER_FIG2), OSQPSettings()
    )
    times = {}
    with c_stdout_silenced():
        for label, step in tqdm(steps.items(), desc="backends"):
            times[label] = time_steps(step, ys, rs, args.repeats)
    out["step_us"] = {k: v * 1e6 for k, v in times.items()}
    hd = times["hildreth"]
    out["ratios"] = {
        "hildreth / DAQP toolkit step": hd / times["qpsolvers:daqp"],
        "hildreth / DAQP bare peer step": hd / times["peer: DAQP via qpsolvers (bare step)"],
        "onboard style / hildreth": times["peer: onboard style (inv(E) each step)"] / hd,
        "OSQP from scratch / OSQP update+warm": times["peer: OSQP set up every step"]
        / times["osqp"],
    }
    print("\nmedian controller step, Np sweep (onboard preset, Hildreth default settings):")
    for n, t in out["np_sweep_us"].items():
        print(f"  Np={n:4d}: {t:8.1f} µs")
    print(f"  ratio Np=400 / Np=25: {out['np_ratio_400_over_25']:.2f}")
    print(f"\nmedian controller step, PAPER_FIG2 controller ({args.steps} replayed samples):")
    for k, v in out["step_us"].items():
        print(f"  {k:42s} {v:9.1f} µs")
    print("\nratios:")
    for k, v in out["ratios"].items():
        print(f"  {k:42s} {v:9.2f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "step_benchmark.json").write_text(json.dumps(out, indent=2))
    print(f"\nwrote {args.out / 'step_benchmark.json'}")


if __name__ == "__main__":
    main()
