"""Bounded solves: every backend on Maros–Meszaros and the issue-18 cases, under a budget.

Run: ``python experiments/bounded_solves/run.py [--budget 0.5] [--backends a,b] [--mm]``.
Each (backend, problem) runs in its own subprocess with a hard 120 s timeout, so that the
version of the toolkit on the path (e.g. the one before the guard) can be measured too.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

CHILD = r'''
import json, sys, time
import numpy as np
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import make_backend
from mpc_casadi.qp.testsets import load_maros_meszaros
name, case, budget = sys.argv[1], sys.argv[2], float(sys.argv[3])
if case.startswith("mm:"):
    p = load_maros_meszaros([case[3:]])[case[3:]].problem
else:
    kw = {"box": dict(lb=-np.ones(2), ub=np.ones(2)), "none": {},
          "G": dict(G=np.array([[1.0, 1.0]]), h=np.array([1.0]))}[case.split(":")[1]]
    p = QPProblem(np.eye(2), np.array([1e140, 0.0]), **kw)
b = make_backend(name, p)
if budget > 0:
    b.set_time_limit(budget)
t = time.perf_counter()
s = b.solve()
wall = time.perf_counter() - t
print(json.dumps({"status": s.status.value, "wall": wall, "native": s.native_status[:80]}))
'''


def run_one(name: str, case: str, budget: float, timeout: float) -> dict:
    t = time.perf_counter()
    try:
        out = subprocess.run(
            [sys.executable, "-c", CHILD, name, case, str(budget)], capture_output=True,
            text=True, timeout=timeout,
        )
        line = [x for x in out.stdout.splitlines() if x.startswith("{")]
        if line:
            return json.loads(line[-1])
        return {"status": f"crash rc={out.returncode}", "wall": time.perf_counter() - t}
    except subprocess.TimeoutExpired:
        return {"status": f"> {timeout:g} s (killed)", "wall": timeout}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=float, default=0.5)
    ap.add_argument("--backends", default="")
    ap.add_argument("--cases", default="q1e140:none,q1e140:box,q1e140:G")
    ap.add_argument("--mm", default="", help="comma-separated Maros–Meszaros names, or 'all'")
    ap.add_argument("--timeout", type=float, default=120.0)
    args = ap.parse_args()
    from mpc_casadi.qp.solvers import available_backends
    from mpc_casadi.qp.testsets import MAROS_MESZAROS_DIR

    names = args.backends.split(",") if args.backends else available_backends()
    cases = [c for c in args.cases.split(",") if c]
    if args.mm == "all":
        cases += [f"mm:{p.stem}" for p in sorted(MAROS_MESZAROS_DIR.glob("*.mat"))]
    elif args.mm:
        cases += [f"mm:{m}" for m in args.mm.split(",")]
    worst = {}
    for name in names:
        for case in cases:
            r = run_one(name, case, args.budget, args.timeout)
            worst[name] = max(worst.get(name, 0.0), r["wall"])
            print(f"{name:20s} {case:16s} {r['status']:20s} {r['wall']:8.3f} s", flush=True)
    print("worst wall-clock per backend:", json.dumps({k: round(v, 3) for k, v in worst.items()}))


if __name__ == "__main__":
    main()
