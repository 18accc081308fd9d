"""Per-step cost of the Python controller on quiet and constrained steps (one run, ratios).

Every contender replays the same recorded measurements and set-points (the Delphin2 constrained
dive: all-move limits, 64 constraint rows; and the onboard preset), interleaved in a shuffled
order in every repeat; a step's time is its median over the repeats, and a contender's number
is the median over the steps of a class ("active": the reference Hildreth QP needed sweeps;
"quiet": the unconstrained optimum was feasible).
"""

from __future__ import annotations

import argparse
import json
import random
import time
from dataclasses import replace
from pathlib import Path

import daqp
import numpy as np
import qpsolvers
from tqdm import tqdm

from mpc_casadi.codegen.runtime import compile_controller
from mpc_casadi.core.quiet import c_stdout_silenced
from mpc_casadi.delphin2.presets import ONBOARD, delphin2_controller, tank_simulator
from mpc_casadi.delphin2.scenarios import AGGRESSIVE, constrained_dive
from mpc_casadi.qp.solvers.daqp_ import DAQP_INF
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings
from mpc_casadi.sim.closed_loop import run_closed_loop

HILDRETH_PRESETS = {
    "hildreth[accurate]": HildrethSettings(),
    "hildreth[paper]": HildrethSettings.paper(),
    "hildreth[fast]": HildrethSettings.fast(),
}


def dive_trace(steps: int):
    """Measurements and set-points of the constrained dive (reference: Hildreth, accurate)."""
    sc = constrained_dive(duration=steps * 0.1)
    from mpc_casadi.qp.crossval import BackendSpec

    ctrl = sc.make_controller(BackendSpec("hildreth", "hildreth", HildrethSettings()))
    run = run_closed_loop(ctrl, sc.make_simulator(), sc.setpoint, sc.steps, events=sc.events)
    return run.y_meas, run.r, run.iterations > 0


def onboard_trace(steps: int):
    ctrl = delphin2_controller(ONBOARD, backend_settings=HildrethSettings())
    run = run_closed_loop(ctrl, tank_simulator(seed=0, u0=ctrl.u), [1.0, 0.0], steps)
    return run.y_meas, run.r, run.iterations > 0


class ControllerStep:
    """``make_step`` of a toolkit controller (or of its compiled run time)."""

    def __init__(self, ctrl):
        self.ctrl = ctrl

    def reset(self):
        self.ctrl.reset()

    def __call__(self, y, r):
        return self.ctrl.make_step(y, r)


class DaqpModelLoop:
    """The bare step against ``daqp.Model`` (set up once, update f/bupper, DAQP's own warm
    start): the controller's observer, q/h, solve, clamp; no checks, no residuals, no log."""

    def __init__(self, ctrl):
        self.c = ctrl
        f = ctrl.formulation
        self.f = f
        self.M, self.g0, self.Gam = f.constraints.M, f.constraints.gamma0, f.constraints.Gamma
        self.lim = ctrl.constraints
        m = self.M.shape[0]
        self.model = daqp.Model()
        self.model.setup(np.ascontiguousarray(f.E), np.zeros(f.E.shape[0]),
                         np.ascontiguousarray(self.M), np.full(m, DAQP_INF),
                         np.full(m, -DAQP_INF), np.zeros(m, dtype=np.intc))
        self.reset()

    def reset(self):
        self.c.observer.reset()
        self.u = self.c.initial_input
        self.model.update(sense=np.zeros(self.M.shape[0], dtype=np.intc))

    def __call__(self, y, r):
        x = self.c.observer.make_step(y)
        q = self.f.Fq @ x - self.f.Rq @ r
        h = self.g0 + self.Gam @ self.u
        self.model.update(f=q, bupper=h)
        du, _, flag, _ = self.model.solve()
        nu = self.u.shape[0]
        u = self.lim.clamp(self.u, du[:nu] if flag > 0 else np.zeros(nu))
        self.c.observer.predict(u - self.u)
        self.u = u
        return u


class DaqpSolveQpStep(DaqpModelLoop):
    """The bare step through ``qpsolvers.solve_qp(..., solver="daqp")`` (DAQP set up per step)."""

    def __call__(self, y, r):
        x = self.c.observer.make_step(y)
        q = self.f.Fq @ x - self.f.Rq @ r
        h = self.g0 + self.Gam @ self.u
        du = qpsolvers.solve_qp(self.f.E, q, self.M, h, solver="daqp")
        nu = self.u.shape[0]
        u = self.lim.clamp(self.u, du[:nu] if du is not None else np.zeros(nu))
        self.c.observer.predict(u - self.u)
        self.u = u
        return u


class OnboardStyleStep(DaqpModelLoop):
    """The step as the onboard Python code does it: E inverted, H formed, Hildreth in loops.

    Per step: ``E⁻¹`` by ``np.linalg.inv``, ``ΦᵀF x``, the unconstrained ΔU, and when a
    constraint is violated ``H = M E⁻¹ Mᵀ`` and Hildreth's element loops (30 sweeps,
    Δλ² < 1e-7), as in Wang's book code that the vehicle software followed.
    """

    def __call__(self, y, r):
        x = self.c.observer.make_step(y)
        f = self.f
        E = f.Phi.T @ f.Phi + np.diag(f.Rbar)
        Einv = np.linalg.inv(E)
        PhiT_F = f.Phi.T @ f.F
        Fvec = -(PhiT_F[:, -f.plant.ny:] @ r - PhiT_F @ x)
        du = -Einv @ Fvec
        gamma = self.g0 + self.Gam @ self.u
        M = self.M
        if np.any(M @ du > gamma):
            H = M @ Einv @ M.T
            K = M @ Einv @ Fvec + gamma
            lam = np.zeros(K.shape[0])
            for _ in range(30):
                lam_p = lam.copy()
                for i in range(K.shape[0]):
                    w = H[i, :] @ lam - H[i, i] * lam[i] + K[i]
                    lam[i] = max(0.0, -w / H[i, i])
                if (lam - lam_p) @ (lam - lam_p) < 10e-8:
                    break
            du = -Einv @ (Fvec + M.T @ lam)
        nu = self.u.shape[0]
        u = self.lim.clamp(self.u, du[:nu])
        self.c.observer.predict(u - self.u)
        self.u = u
        return u


def contenders(make, compiled: bool):
    """All steps to time, built by ``make(backend, settings)`` for one scenario."""
    steps = {label: ControllerStep(make("hildreth", s)) for label, s in HILDRETH_PRESETS.items()}
    steps["daqp (native backend)"] = ControllerStep(make("daqp", None))
    steps["qpsolvers:daqp"] = ControllerStep(make("qpsolvers:daqp", None))
    steps["bare loop: daqp.Model"] = DaqpModelLoop(make("hildreth", None))
    steps["bare loop: qpsolvers.solve_qp daqp"] = DaqpSolveQpStep(make("hildreth", None))
    steps["peer: onboard-style Python step"] = OnboardStyleStep(make("hildreth", None))
    if compiled:
        for label in ("accurate", "fast"):
            steps[f"compiled run time ({label})"] = ControllerStep(
                compile_controller(make("hildreth", HILDRETH_PRESETS[f"hildreth[{label}]"]))
            )
    return steps


def time_interleaved(steps, ys, rs, repeats, desc):
    """Per-step times [repeat, step] of every contender, contenders shuffled in each repeat."""
    out = {k: np.empty((repeats, len(ys))) for k in steps}
    order = list(steps)
    rng = random.Random(0)
    with c_stdout_silenced():
        for rep in tqdm(range(repeats), desc=desc):
            rng.shuffle(order)
            for label in order:
                step = steps[label]
                step.reset()
                t = out[label][rep]
                for k, (y, r) in enumerate(zip(ys, rs, strict=True)):
                    t0 = time.perf_counter()
                    step(y, r)
                    t[k] = time.perf_counter() - t0
    return out


def summarise(times, active):
    """Median over repeats per step, then median over the active / quiet / all steps [µs]."""
    res = {}
    for label, t in times.items():
        per_step = np.median(t, axis=0) * 1e6
        res[label] = {
            "all": float(np.median(per_step)),
            "quiet": float(np.median(per_step[~active])) if (~active).any() else float("nan"),
            "active": float(np.median(per_step[active])) if active.any() else float("nan"),
        }
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    out: dict[str, object] = {"steps": args.steps, "repeats": args.repeats,
                              "daqp": "0.11.0 (daqp.Model / qpsolvers " + qpsolvers.__version__
                              + ")"}

    ys, rs, active = dive_trace(args.steps)

    def make_dive(backend, settings):
        return delphin2_controller(replace(AGGRESSIVE, backend=backend),
                                   backend_settings=settings or HildrethSettings(),
                                   fallback=FallbackSettings()) if backend == "hildreth" else \
            delphin2_controller(replace(AGGRESSIVE, backend=backend),
                                fallback=FallbackSettings())

    dive = summarise(time_interleaved(contenders(make_dive, True), ys, rs, args.repeats,
                                      "constrained dive"), active)
    out["dive_active_steps"] = int(active.sum())
    out["dive_us"] = dive

    ys, rs, active_o = onboard_trace(args.steps)

    def make_onboard(backend, settings):
        kw = {"backend_settings": settings or HildrethSettings()} if backend == "hildreth" else {}
        return delphin2_controller(replace(ONBOARD, backend=backend), **kw)

    onboard = summarise(time_interleaved(contenders(make_onboard, True), ys, rs, args.repeats,
                                         "onboard preset"), active_o)
    out["onboard_us"] = onboard

    # the fastest preset that solves exactly (the paper preset stops after 30 sweeps)
    fastest = min(("hildreth[accurate]", "hildreth[fast]"), key=lambda k: dive[k]["active"])
    bare = "bare loop: daqp.Model"
    ratios = {
        f"active: fastest hildreth ({fastest}) / daqp backend":
            (dive[fastest]["active"] / dive["daqp (native backend)"]["active"], 1.0),
        "active: daqp backend / bare daqp.Model loop":
            (dive["daqp (native backend)"]["active"] / dive[bare]["active"], 1.5),
        "active: compiled run time (fast) / bare daqp.Model loop":
            (dive["compiled run time (fast)"]["active"] / dive[bare]["active"], 0.5),
        "quiet: compiled run time (fast) / bare daqp.Model loop":
            (dive["compiled run time (fast)"]["quiet"] / dive[bare]["quiet"], 0.5),
        "onboard: compiled run time (fast) / bare daqp.Model loop":
            (onboard["compiled run time (fast)"]["all"] / onboard[bare]["all"], 0.5),
        "active: compiled run time (accurate) / bare daqp.Model loop":
            (dive["compiled run time (accurate)"]["active"] / dive[bare]["active"], None),
        f"active: onboard-style Python step / {fastest}":
            (dive["peer: onboard-style Python step"]["active"] / dive[fastest]["active"], None),
        "active: onboard-style Python step / compiled run time (fast)":
            (dive["peer: onboard-style Python step"]["active"]
             / dive["compiled run time (fast)"]["active"], None),
        "active: daqp backend / qpsolvers:daqp":
            (dive["daqp (native backend)"]["active"] / dive["qpsolvers:daqp"]["active"], None),
        "active: hildreth[accurate] / daqp backend":
            (dive["hildreth[accurate]"]["active"] / dive["daqp (native backend)"]["active"], None),
    }
    out["ratios"] = {k: {"measured": v, "goal_max": g} for k, (v, g) in ratios.items()}

    print(f"\nconstrained dive: {args.steps} steps, {int(active.sum())} active; onboard preset: "
          f"{int(active_o.sum())} active; medians over {args.repeats} interleaved repeats [µs]")
    print(f"  {'contender':40s} {'dive quiet':>11s} {'dive active':>12s} {'onboard':>9s}")
    for label in dive:
        print(f"  {label:40s} {dive[label]['quiet']:11.1f} {dive[label]['active']:12.1f} "
              f"{onboard[label]['all']:9.1f}")
    print("\nratios (goal):")
    for k, (v, g) in ratios.items():
        verdict = "" if g is None else (" met" if v <= g else " NOT met")
        print(f"  {k:58s} {v:7.3f}" + ("" if g is None else f"  (≤ {g}){verdict}"))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "step_benchmark.json").write_text(json.dumps(out, indent=2))
    print(f"\nwrote {args.out / 'step_benchmark.json'}")


if __name__ == "__main__":
    main()
