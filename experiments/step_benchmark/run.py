"""Per-step cost of the Python controller on quiet and constrained steps (one run, ratios).

Every contender replays the same recorded measurements and set-points (the Delphin2 constrained
dive with all-move limits at Nc = 8, 32 and Np = Nc = 64: 64, 256 and 512 constraint rows; and
the onboard preset), interleaved in a shuffled order in every repeat; a step's time is its CPU
time (``time.process_time``), its median over the repeats, and a contender's number is the
median over the steps of a class ("active": the reference Hildreth QP, fast preset, needed
sweeps; "quiet": the unconstrained optimum was feasible).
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

DAQP_PEER_VERSION = "0.11.0"
HILDRETH_PRESETS = {
    "hildreth[accurate]": HildrethSettings(),
    "hildreth[paper]": HildrethSettings.paper(),
    "hildreth[fast]": HildrethSettings.fast(),
}


def dive_trace(steps: int, tuning=AGGRESSIVE):
    """Measurements and set-points of the constrained dive (reference: Hildreth, fast preset)."""
    sc = constrained_dive(tuning=tuning, duration=steps * 0.1)
    from mpc_casadi.qp.crossval import BackendSpec

    ctrl = sc.make_controller(BackendSpec("hildreth", "hildreth", HildrethSettings.fast()))
    run = run_closed_loop(ctrl, sc.make_simulator(), sc.setpoint, sc.steps, events=sc.events)
    return run.y_meas, run.r, run.iterations > 0


def onboard_trace(steps: int):
    ctrl = delphin2_controller(ONBOARD, backend_settings=HildrethSettings.fast())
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


def contenders(make, small: bool):
    """All steps to time, built by ``make(backend, settings)`` for one scenario.

    ``small``: also the contenders too slow for the large problems (Hildreth's accurate and
    paper presets in Python, the onboard-style step, the compiled accurate Hildreth step).
    """
    presets = HILDRETH_PRESETS if small else {"hildreth[fast]": HildrethSettings.fast()}
    steps = {label: ControllerStep(make("hildreth", s)) for label, s in presets.items()}
    steps["daqp (native backend)"] = ControllerStep(make("daqp", None))
    steps["qpsolvers:daqp"] = ControllerStep(make("qpsolvers:daqp", None))
    steps["bare loop: daqp.Model"] = DaqpModelLoop(make("hildreth", None))
    steps["bare loop: qpsolvers.solve_qp daqp"] = DaqpSolveQpStep(make("hildreth", None))
    if small:
        steps["peer: onboard-style Python step"] = OnboardStyleStep(make("hildreth", None))
    for label in ("accurate", "fast") if small else ("fast",):
        steps[f"compiled run time (hildreth {label})"] = ControllerStep(
            compile_controller(make("hildreth", HILDRETH_PRESETS[f"hildreth[{label}]"]))
        )
    steps["compiled run time (daqp)"] = ControllerStep(compile_controller(make("daqp", None)))
    return steps


def time_interleaved(steps, ys, rs, repeats, desc, clock=time.process_time):
    """Per-step CPU times [repeat, step] of every contender, shuffled in each repeat."""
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
                    t0 = clock()
                    step(y, r)
                    t[k] = clock() - t0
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


CASES = (
    # name, tuning, trace kind, small (every contender, the long trace)
    ("dive Nc=8 (64 rows)", AGGRESSIVE, "dive", True),
    ("dive Nc=32 (256 rows)", replace(AGGRESSIVE, Nc=32), "dive", False),
    ("dive Np=Nc=64 (512 rows)", replace(AGGRESSIVE, Np=64, Nc=64), "dive", False),
    ("onboard preset (8 rows)", ONBOARD, "onboard", True),
)
BARE = "bare loop: daqp.Model"
TOOLKIT_DAQP = "daqp (native backend)"


def goal_ratios(res):
    """The issue's ratios (value, goal or None) from the per-case summaries."""
    ratios = {}
    for name, row in res.items():
        if name.startswith("onboard"):
            continue
        for cls in ("active", "quiet"):
            ratios[f"{name}, {cls}: toolkit daqp / bare daqp.Model loop"] = (
                row[TOOLKIT_DAQP][cls] / row[BARE][cls], 1.5)
        toolkit = [k for k in row if k.startswith(("hildreth", "qpsolvers:"))]
        for k in toolkit:
            ratios[f"{name}, active: toolkit {k} / toolkit daqp"] = (
                row[k]["active"] / row[TOOLKIT_DAQP]["active"], None)
        best = min([*toolkit, TOOLKIT_DAQP], key=lambda k: row[k]["active"])
        ratios[f"{name}, active: best toolkit backend ({best}) / toolkit daqp"] = (
            row[best]["active"] / row[TOOLKIT_DAQP]["active"], 1.0)
        compiled = [k for k in row if k.startswith("compiled")]
        for k in compiled:
            for cls in ("active", "quiet"):
                goal = None if "512" in name else 1.0
                ratios[f"{name}, {cls}: {k} / bare daqp.Model loop"] = (
                    row[k][cls] / row[BARE][cls], goal)
    onb = res.get("onboard preset (8 rows)")
    if onb:
        ratios["onboard, all: toolkit daqp / bare daqp.Model loop"] = (
            onb[TOOLKIT_DAQP]["all"] / onb[BARE]["all"], 1.5)
        for k in onb:
            if k.startswith("compiled"):
                ratios[f"onboard, all: {k} / bare daqp.Model loop"] = (
                    onb[k]["all"] / onb[BARE]["all"], None)
    return ratios


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--large-steps", type=int, default=200,
                    help="steps of the 256- and 512-row dives (default: %(default)s)")
    ap.add_argument("--large-repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    out: dict[str, object] = {
        "steps": args.steps, "repeats": args.repeats, "large_steps": args.large_steps,
        "large_repeats": args.large_repeats, "clock": "time.process_time (CPU time)",
        "peers": f"daqp {DAQP_PEER_VERSION} (daqp.Model), qpsolvers {qpsolvers.__version__}",
    }
    res: dict[str, dict] = {}
    counts: dict[str, tuple[int, int]] = {}
    for name, tuning, kind, small in CASES:
        steps, repeats = ((args.steps, args.repeats) if small
                          else (args.large_steps, args.large_repeats))
        ys, rs, active = dive_trace(steps, tuning) if kind == "dive" else onboard_trace(steps)

        def make(backend, settings, tuning=tuning, kind=kind):
            kw = {}
            if backend == "hildreth":
                kw["backend_settings"] = settings or HildrethSettings()
            if kind == "dive":
                kw["fallback"] = FallbackSettings()
            return delphin2_controller(replace(tuning, backend=backend), **kw)

        times = time_interleaved(contenders(make, small), ys, rs, repeats, name)
        res[name] = summarise(times, active)
        counts[name] = (int(active.sum()), len(ys))
    ratios = goal_ratios(res)
    out["cases"] = {k: {"active_steps": counts[k][0], "steps": counts[k][1], "us": v}
                    for k, v in res.items()}
    out["ratios"] = {k: {"measured": v, "goal_max": g} for k, (v, g) in ratios.items()}
    labels = list(dict.fromkeys(k for row in res.values() for k in row))
    print("\nmedian CPU time per step [µs] (median over repeats, then over the steps of a class)")
    for name, row in res.items():
        a, n = counts[name]
        print(f"\n{name}: {a}/{n} active steps")
        print(f"  {'contender':42s} {'quiet':>9s} {'active':>10s} {'all':>9s}")
        for label in labels:
            if label in row:
                r = row[label]
                print(f"  {label:42s} {r['quiet']:9.1f} {r['active']:10.1f} {r['all']:9.1f}")
    print("\nratios (goal):")
    for k, (v, g) in ratios.items():
        verdict = "" if g is None else (" met" if v <= g else " NOT met")
        print(f"  {k:95s} {v:7.3f}" + ("" if g is None else f"  (≤ {g}){verdict}"))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "step_benchmark.json").write_text(json.dumps(out, indent=2))
    print(f"\nwrote {args.out / 'step_benchmark.json'}")


if __name__ == "__main__":
    main()
