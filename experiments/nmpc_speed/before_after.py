"""The default RTI step before and after the speed work, against IPOPT and do-mpc, in one process.

The toolkit at an earlier revision (``--before``, default the commit the speed work started
from) is extracted with ``git archive`` into a temporary folder as the package
``mpc_casadi_before`` (every ``mpc_casadi`` name in it renamed), so both versions run side by
side in this process. Contenders: ``rti-before`` (that revision's default RTI), ``rti`` (this
checkout's), ``ipopt`` (this checkout's IPOPT contender of ``run.py``) and, with every move free
(Nc = N), do-mpc 5.1.2 behind the same EKF. The closed loops are stepped together, the order
rotated every step (``run.lockstep``); CPU-time medians; the whole set repeated ``--repeats``
times (the machine is loaded: the spread between repeats is printed).
"""
# ruff: noqa: E402  (the thread limits below must be set before numpy is imported)

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import importlib
import json
import re
import subprocess
import sys
import tarfile
import tempfile
import warnings
from dataclasses import replace
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).parent
REPO = HERE.parent.parent
sys.path.insert(0, str(HERE))
import run  # this experiment's contenders and lock-step loop

#: The commit the speed work of the ``rtifast`` branch started from.
DEFAULT_BEFORE = "0855a81"


def extract_before(rev: str, dest: Path) -> None:
    """``mpc_casadi`` at ``rev`` as the package ``mpc_casadi_before`` under ``dest``."""
    blob = subprocess.run(["git", "-C", str(REPO), "archive", rev, "mpc_casadi"],
                          check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(blob)) as tar:
        tar.extractall(dest, filter="data")
    src = dest / "mpc_casadi"
    pkg = dest / "mpc_casadi_before"
    src.rename(pkg)
    word = re.compile(r"\bmpc_casadi\b")
    for path in pkg.rglob("*.py"):
        path.write_text(word.sub("mpc_casadi_before", path.read_text()))


def before_controller(old: Any, N: int, Nc: int, test: Any) -> Any:
    """The earlier revision's default RTI on the same problem as ``run.toolkit_controller``."""
    presets = importlib.import_module("mpc_casadi_before.delphin2.presets")
    model = old.delphin2.delphin2_model(thruster_lag=True)
    s = old.nmpc.NMPCSettings(Np=N, dt=presets.CONTROL_PERIOD, Nc=Nc, output_weight=1.0,
                              du_weight=run.R, solver="rti")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return old.nmpc.NMPCController(model, s, constraints=presets.ONBOARD_LIMITS,
                                       backend="qpsolvers:daqp", x0=test.initial_state(),
                                       u0=test.initial_input(), estimator="input", record=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default=DEFAULT_BEFORE, help="git revision of the 'before'")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=8.0, help="closed-loop seconds per run")
    ap.add_argument("--cases", default="50x8,50x50,200x8")
    ap.add_argument("--out", type=Path, default=HERE / "results" / "before_after.json")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="mpc_before_"))
    extract_before(args.before, tmp)
    sys.path.insert(0, str(tmp))
    old = importlib.import_module("mpc_casadi_before")
    importlib.import_module("mpc_casadi_before.nmpc")
    importlib.import_module("mpc_casadi_before.delphin2")
    build = run.build

    def build_any(name: str, N: int, Nc: int, test: Any) -> Any:
        if name == "rti-before":
            return before_controller(old, N, Nc, test)
        return build(name, N, Nc, test)

    run.build = build_any
    test = replace(run.PAPER_TANK_TEST, duration=args.duration)
    lines = [f"# RTI before ({args.before}) and after, one process; load at start: "
             f"{run.uptime()}", f"versions: {run.versions()}"]
    result: dict[str, Any] = {"before": args.before, "versions": run.versions(), "cases": {}}
    for case in args.cases.split(","):
        N, Nc = (int(v) for v in case.split("x"))
        names = ["rti-before", "rti", "ipopt"]
        if Nc == N and run.dompc_peer.available():
            names.append("do-mpc")
        reps = []
        for _ in range(args.repeats):
            res = run.lockstep(names, N, Nc, test)
            res.pop("_controllers")
            reps.append({n: res[n]["cpu_ms"] for n in names}
                        | {f"{n} statuses": res[n]["statuses"] for n in names}
                        | {"max_depth_diff_rti_vs_before_cm":
                           res["rti"]["max_depth_diff_vs_rti-before_cm"]})
        med = {n: float(np.median([r[n] for r in reps])) for n in names}
        spread = {n: (min(r[n] for r in reps), max(r[n] for r in reps)) for n in names}
        ratios = {f"{b}/{a}": med[b] / med[a] for a in ("rti-before", "rti")
                  for b in names if b not in ("rti-before", "rti")}
        ratios["rti-before/rti"] = med["rti-before"] / med["rti"]
        result["cases"][case] = {"repeats": reps, "median_cpu_ms": med, "ratios": ratios,
                                 "uptime": run.uptime()}
        lines += ["", f"## N = {N}, Nc = {Nc} ({test.steps} steps × {args.repeats} repeats; "
                  f"load: {run.uptime()})"]
        for n in names:
            lo, hi = spread[n]
            lines.append(f"  {n:12s} {med[n]:9.3f} ms  (repeats {lo:.3f} … {hi:.3f})  "
                         f"{reps[-1][n + ' statuses']}")
        lines.append("  ratios: " + ", ".join(f"{k} {v:.1f}×" for k, v in ratios.items()))
        lines.append("  max depth difference rti vs rti-before: "
                     + ", ".join(f"{r['max_depth_diff_rti_vs_before_cm']:.2g} cm" for r in reps))
        print("\n".join(lines[-len(names) - 4:]), flush=True)
    lines.append(f"load at end: {run.uptime()}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str))
    (args.out.with_suffix(".txt")).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
