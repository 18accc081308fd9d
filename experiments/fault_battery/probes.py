"""Probes of the issue's controller failures: IPOPT max_iter, a guess off the domain, threads."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import casadi as ca
import numpy as np

import mpc_casadi as mc
from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc
from mpc_casadi.delphin2.presets import ONBOARD, delphin2_controller, tank_simulator
from mpc_casadi.nmpc import NMPCController, NMPCSettings


def ipopt_max_iter(max_iter: int, steps: int = 350) -> str:
    """IPOPT with a tiny iteration cap on the tank: how many answers are applied."""
    base = delphin2_nmpc(NMPC_FIG2)
    s = replace(base.settings, solver="ipopt", ipopt_options={"ipopt.max_iter": max_iter})
    x0 = np.r_[0.0, 0.0, 0.0, 0.0, base.initial_input]
    ctrl = NMPCController(base.model, s, base.constraints, x0=x0, u0=base.initial_input,
                          estimator="input")
    sim = tank_simulator()
    for _ in range(steps):
        sim.advance(ctrl.make_step(sim.measure(), [1.0, 0.0]))
    c = ctrl.counters
    return (f"IPOPT max_iter={max_iter}: {c.qp}/{steps} applied as solver answers, "
            f"{c.shifted_plan} shifted plan, {c.hold} hold; statuses {c.statuses}; "
            f"final depth {sim.output()[0]:.3f} m")


def sqrt_domain() -> str:
    """ẋ = −√x + u: the RTI guess is pushed outside the domain (x < 0) after 5 steps."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    model = mc.Model(x, u, -ca.sqrt(x) + u, x)
    settings = NMPCSettings(Np=20, dt=0.5, Nc=5, output_weight=1.0, du_weight=0.1, substeps=10)
    limits = mc.InputConstraints(u_min=[0.0], u_max=[2.0], du_min=[-1.0], du_max=[1.0])
    ctrl = NMPCController(model, settings, limits, x0=[1.0], u0=[1.0])

    def plant(xv: float, uv: float) -> float:
        for _ in range(50):
            xv = max(xv + 0.01 * (-np.sqrt(max(xv, 0.0)) + uv), 0.0)
        return xv

    xt = 1.0
    for _ in range(5):
        xt = plant(xt, ctrl.make_step([xt], [0.5])[0])
    ctrl._Z[:, 0] = -1.0
    for _ in range(40):
        xt = plant(xt, ctrl.make_step([xt], [0.5])[0])
    answered = sum(r.source == "qp" for r in ctrl.log[-30:])
    return (f"sqrt model, guess set to x = -1 after step 5: {answered}/30 of the last steps "
            f"answered by the solver, x = {xt:.3f} (r = 0.5); statuses {ctrl.counters.statuses}")


def threads() -> str:
    """One controller stepped from two threads at once."""
    ctrl = delphin2_controller()
    errors: list[str] = []

    def work() -> None:
        for _ in range(2000):
            try:
                ctrl.make_step(np.array([0.5, 0.0]), np.array([1.0, 0.0]))
            except Exception as exc:  # counted by type
                errors.append(type(exc).__name__)

    ts = [threading.Thread(target=work) for _ in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    kinds = {e: errors.count(e) for e in set(errors)}
    return f"one controller, two threads × 2000 steps: {ctrl.counters.qp} steps, errors {kinds}"


def step_time(kind: str) -> str:
    """CPU time per step: min and median over batches (linear: 15 × 200, NMPC: 8 × 60)."""
    if kind == "linear":
        ctrl, n, reps = delphin2_controller(ONBOARD), 200, 15
    else:
        ctrl, n, reps = delphin2_nmpc(NMPC_FIG2), 60, 8
    sim = tank_simulator()
    ys = [sim.measure() for _ in range(n)]
    r = np.array([1.0, 0.0])
    per = []
    for _ in range(reps):
        ctrl.reset()
        t0 = time.process_time()
        for y in ys:
            ctrl.make_step(y, r)
        per.append((time.process_time() - t0) / n)
    lo, mid = min(per) * 1e6, float(np.median(per)) * 1e6
    return f"{kind} step CPU time: min {lo:.0f} µs, median {mid:.0f} µs"


if __name__ == "__main__":
    for line in (ipopt_max_iter(1), ipopt_max_iter(2), sqrt_domain(), threads(),
                 step_time("linear"), step_time("nmpc")):
        print(line, flush=True)
