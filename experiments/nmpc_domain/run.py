"""The NMPC on a model with a restricted domain: the tank ẋ = −√x + u (x ≥ 0) at set-points 0…2."""

from __future__ import annotations

import argparse
import os
import platform
import time
import warnings
from collections import Counter
from pathlib import Path

import casadi as ca
import numpy as np

import mpc_casadi as mc
from mpc_casadi.nmpc import NMPCController, NMPCSettings

STEPS = 200
TAIL = 50
TOL = 0.01  # |x − r| over the last 50 steps [tank units; the range is 0 … 4]

#: (label, solver, formulation, state bounds)
CONFIGS = (
    ("RTI condensed", "rti", "condensed", None),
    ("RTI sparse", "rti", "sparse", None),
    ("RTI structured", "rti", "structured", None),
    ("SQP", "sqp", "auto", None),
    ("IPOPT", "ipopt", "auto", None),
    ("SQP, x ≥ 0.01", "sqp", "auto", (0.01, np.inf)),
    ("IPOPT, x ≥ 0.01", "ipopt", "auto", (0.01, np.inf)),
)
#: (set-point, initial state of plant and controller)
CASES = ((0.0, 1.0), (0.0, 4.0), (0.0, 0.0), (0.5, 4.0), (2.0, 0.0), (2.0, 1.0))


def controller(solver: str, formulation: str, x0: float, bounds) -> NMPCController:
    """The NMPC of the tank: Np = 20, dt = 0.5 s, Nc = 5, RK4 with 10 substeps, 0 ≤ u ≤ 2."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    model = mc.Model(x, u, -ca.sqrt(x) + u, x)
    settings = NMPCSettings(Np=20, dt=0.5, Nc=5, output_weight=1.0, du_weight=0.1, substeps=10,
                            solver=solver, formulation=formulation)
    limits = mc.InputConstraints(u_min=[0.0], u_max=[2.0], du_min=[-1.0], du_max=[1.0])
    sb = None if bounds is None else ([bounds[0]], [bounds[1]])
    return NMPCController(model, settings, limits, x0=[x0], u0=[1.0], state_bounds=sb)


def plant(x: float, u: float) -> float:
    """One 0.5 s period of the tank: 50 Euler steps of 0.01 s, the level clamped at 0."""
    for _ in range(50):
        x = max(x + 0.01 * (-np.sqrt(max(x, 0.0)) + u), 0.0)
    return x


def episode(solver: str, formulation: str, bounds, r: float, x0: float, noise: float) -> dict:
    """200 steps; counts of solver answers, the tail error and the statuses."""
    rng = np.random.default_rng(0)
    lower = -np.inf if bounds is None else bounds[0]
    errors = 0
    try:
        ctrl = controller(solver, formulation, x0, bounds)
    except Exception as exc:  # reported as a row, never hidden
        return {"error": f"{type(exc).__name__}: {exc}"}
    x, xs = x0, []
    for _ in range(STEPS):
        y = x + noise * rng.standard_normal()
        try:
            u = ctrl.make_step([y], [r])[0]
        except Exception as exc:  # counted: the goal is 0
            errors += 1
            ctrl.last_error = f"{type(exc).__name__}: {exc}"
            u = ctrl.u[0]
        x = plant(x, u)
        xs.append(x)
    src = [rec.source for rec in ctrl.log]
    return {
        "solved": sum(s == "qp" for s in src),
        "tail": sum(s == "qp" for s in src[-TAIL:]),
        "err": float(np.max(np.abs(np.array(xs[-TAIL:]) - r))),
        # the nearest admissible level: a state bound x ≥ 0.01 moves the target r = 0 there
        "err_target": float(np.max(np.abs(np.array(xs[-TAIL:]) - max(r, lower)))),
        "statuses": dict(Counter(rec.status.value for rec in ctrl.log)),
        "reseeds": ctrl.reseeds,
        "exceptions": errors,
    }


def main() -> None:
    """Run every configuration on every case; print and write the table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--noise", type=float, default=0.0, help="sensor noise σ (default 0)")
    args = ap.parse_args()
    if not (np.isfinite(args.noise) and args.noise >= 0):
        ap.error(f"--noise must be finite and ≥ 0, got {args.noise}")
    warnings.simplefilter("ignore")
    t0 = time.perf_counter()
    lines = [
        "| configuration | r | x0 | solver steps /200 | solver steps last 50 | "
        f"max abs(x − r) last 50 | met (50, and < {TOL} from max(r, x_min)) | statuses | "
        "re-seeds | exceptions |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, solver, form, bounds in CONFIGS:
        for r, x0 in CASES:
            res = episode(solver, form, bounds, r, x0, args.noise)
            if "error" in res:
                row = f"| {label} | {r} | {x0} | construction failed: {res['error']} |||||||"
            else:
                met = "yes" if res["tail"] == TAIL and res["err_target"] < TOL else "no"
                st = ", ".join(f"{k} {v}" for k, v in sorted(res["statuses"].items()))
                row = (f"| {label} | {r} | {x0} | {res['solved']} | {res['tail']} | "
                       f"{res['err']:.4f} | {met} | {st} | {res['reseeds']} | "
                       f"{res['exceptions']} |")
            lines.append(row)
            print(row, flush=True)
    out = Path(__file__).parent / "results"
    out.mkdir(exist_ok=True)
    name = "domain.md" if args.noise == 0 else f"domain_noise{args.noise:g}.md"
    (out / name).write_text("\n".join(lines) + "\n")
    print(f"wall {time.perf_counter() - t0:.1f} s, load {os.getloadavg()[0]:.1f}, python "
          f"{platform.python_version()}, casadi {ca.__version__}")


if __name__ == "__main__":
    main()
