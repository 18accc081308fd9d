"""Bounded, honest, recovering QP backends: the issue-18 cases and Maros–Meszaros under a budget.

Run: ``python experiments/bounded_solves/run.py [--budget 0.5] [--backends a,b] [--mm all]``.
Every (backend, case) runs in a subprocess with a hard timeout (``--timeout``), so the toolkit
on ``PYTHONPATH`` can be measured whatever it does, e.g. the version before the guard with
``--budget 0`` (no time limit set). Cases:

``q1e140:<kind>``  P = I (n = 2), q = [1e140, 0], ``kind`` none / box / G: status and wall time
``restore``        a normal QP, then q = [1e140, 0], reset, the normal QP again three times:
                   the statuses and whether x equals a fresh backend's (answers "guard worker
                   not ready", while a killed worker's successor starts, are counted and retried)
``zero_rows``      a QP with 0-row G and A blocks (quadprog failed it)
``mm:<NAME>``      a Maros–Meszaros problem of :func:`load_maros_meszaros`
``nmpc:<solver>``  the NMPC (rti / sqp) on Delphin2: 5 normal steps, 3 with a set-point of 1e130
                   (q absurd), 5 normal: statuses of the bad steps, worst solve time ("wall"),
                   worst step time after the first ("step_max"), whether it recovered
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r'''
import json, sys, time
import numpy as np
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import make_backend
name, budget, cases = sys.argv[1], float(sys.argv[2]), sys.argv[3].split(",")

START = {}

def bounded(p):
    b = make_backend(name, p)
    if budget > 0:
        t = time.perf_counter()
        b.set_time_limit(budget)
        START["set_time_limit"] = time.perf_counter() - t
    return b

def restored_solve(b):
    """Solve; answers "worker not ready" (a guard worker still starting) are counted, retried."""
    waits = 0
    while True:
        s, w = timed(b)
        if not (s.status.value == "time_limit" and "not ready" in s.native_status) or waits > 200:
            return s, w, waits
        waits += 1

def timed(b):
    t = time.perf_counter()
    s = b.solve()
    return s, time.perf_counter() - t

for case in cases:
    out = {"case": case}
    if case.startswith("mm:"):
        from mpc_casadi.qp.testsets import load_maros_meszaros
        s, w = timed(bounded(load_maros_meszaros([case[3:]])[case[3:]].problem))
        out.update(status=s.status.value, wall=w)
    elif case.startswith("q1e140:"):
        kw = {"box": dict(lb=-np.ones(2), ub=np.ones(2)), "none": {},
              "G": dict(G=np.array([[1.0, 1.0]]), h=np.array([1.0]))}[case.split(":")[1]]
        s, w = timed(bounded(QPProblem(np.eye(2), np.array([1e140, 0.0]), **kw)))
        out.update(status=s.status.value, wall=w)
    elif case == "zero_rows":
        p = QPProblem(np.eye(2), np.array([1.0, -1.0]), np.zeros((0, 2)), np.zeros(0),
                      np.zeros((0, 2)), np.zeros(0))
        s, w = timed(bounded(p))
        ok = s.status.has_iterate and np.allclose(s.x, [-1.0, 1.0], atol=1e-5)
        out.update(status=s.status.value, wall=w, x_ok=bool(ok))
    elif case == "restore":
        q0 = np.array([1.0, -1.0])
        p = QPProblem(np.eye(2), q0, np.array([[1.0, 1.0]]), np.array([1.0]),
                      lb=-5 * np.ones(2), ub=5 * np.ones(2))
        b = bounded(p)
        b.solve()
        b.update(q=np.array([1e140, 0.0]))
        s, w = timed(b)
        b.reset_warm_start()
        b.update(q=q0)
        again, walls, waits = [], [], 0
        for _ in range(3):
            a, wa, nw = restored_solve(b)
            again.append(a)
            walls.append(wa)
            waits += nw
        out.update(status=s.status.value, wall=max([w, *walls]), not_ready_answers=waits,
                   restored=[a.status.value for a in again],
                   x_ok=all(a.status.has_iterate and np.allclose(a.x, [-1.0, 1.0], atol=1e-4)
                            for a in again))
    elif case.startswith("nmpc:"):
        # the RTI/SQP controller on Delphin2 with this backend: 5 normal steps, 3 steps whose
        # set-point (1e130, let through by wide-open ranges) makes q absurd, 5 normal steps
        from mpc_casadi.delphin2 import ONBOARD_LIMITS, delphin2_model
        from mpc_casadi.nmpc import NMPCController, NMPCSettings
        from mpc_casadi.shell.fallback import FallbackSettings
        x_rest = np.array([0.0, 0.0, 0.0, 0.0, 0.7, 0.7])
        fb = FallbackSettings(setpoint_valid_min=-np.inf, setpoint_valid_max=np.inf,
                              output_min=-np.inf, output_max=np.inf, max_innovation=np.inf,
                              solve_time_periods=budget / 0.1)
        t = time.perf_counter()
        ctrl = NMPCController(delphin2_model(), NMPCSettings(Np=10, dt=0.1, Nc=3,
                              solver=case.split(":")[1], max_iter=5), ONBOARD_LIMITS,
                              backend=name, x0=x_rest, estimator="state", fallback=fb)
        START["construct"] = time.perf_counter() - t
        steps = []
        for r in [1.0] * 5 + [1e130] * 3 + [1.0] * 5:
            t = time.perf_counter()
            ctrl.make_step(x_rest, [r, 0.0])
            rec = ctrl.log[-1]
            steps.append((time.perf_counter() - t, rec.solve_time, rec.status.value, rec.source))
        out.update(status="/".join(sorted({s[2] for s in steps[5:8]})),
                   wall=max(s[1] for s in steps), step_max=max(s[0] for s in steps[1:]),
                   recovered=all(s[3] == "qp" for s in steps[-3:]))
    out.update(START)
    print(json.dumps(out), flush=True)
'''


def run_backend(name: str, cases: list[str], budget: float, timeout: float) -> list[dict]:
    """Run the cases of one backend, one subprocess per case (a stall cannot hide the rest)."""
    rows = []
    for case in cases:
        try:
            out = subprocess.run(
                [sys.executable, "-c", CHILD, name, str(budget), case], capture_output=True,
                text=True, timeout=timeout,
            )
            lines = [x for x in out.stdout.splitlines() if x.startswith("{")]
            rows.append(json.loads(lines[-1]) if lines else
                        {"case": case, "status": f"crash (rc {out.returncode})", "wall": None})
        except subprocess.TimeoutExpired:
            rows.append({"case": case, "status": f"> {timeout:g} s, killed", "wall": timeout})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=float, default=0.5, help="set_time_limit (0: none)")
    ap.add_argument("--backends", default="")
    ap.add_argument("--cases", default="q1e140:none,q1e140:box,q1e140:G,restore,zero_rows")
    ap.add_argument("--mm", default="", help="comma-separated Maros–Meszaros names, or 'all'")
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args()
    from mpc_casadi.qp.solvers import available_backends
    from mpc_casadi.qp.testsets import MAROS_MESZAROS_DIR

    names = args.backends.split(",") if args.backends else available_backends()
    cases = [c for c in args.cases.split(",") if c]
    if args.mm == "all":
        cases += [f"mm:{p.stem}" for p in sorted(MAROS_MESZAROS_DIR.glob("*.mat"))]
    elif args.mm:
        cases += [f"mm:{m}" for m in args.mm.split(",")]
    print("load average at start:", " ".join(f"{x:.1f}" for x in os.getloadavg()), flush=True)
    worst: dict[str, float] = {}
    for name in names:
        for r in run_backend(name, cases, args.budget, args.timeout):
            wall = r.get("wall")
            worst[name] = max(worst.get(name, 0.0), wall or 0.0)
            extra = {
                k: (round(r[k], 2) if isinstance(r[k], float) else r[k])
                for k in ("restored", "x_ok", "not_ready_answers", "set_time_limit", "construct",
                          "step_max", "recovered") if k in r
            }
            w = "   crash" if wall is None else f"{wall:8.3f}"
            print(f"{name:20s} {r['case']:14s} {r['status']:22s} {w} s {extra or ''}", flush=True)
    rounded = {k: round(v, 3) for k, v in worst.items()}
    print("worst wall-clock per backend [s]:", json.dumps(rounded))
    print("load average at end:", " ".join(f"{x:.1f}" for x in os.getloadavg()), flush=True)


if __name__ == "__main__":
    main()
