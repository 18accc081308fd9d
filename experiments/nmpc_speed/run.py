"""How fast the toolkit's NMPC step is: RTI variants against SQP, IPOPT and external peers.

Delphin2 depth–pitch NMPC (nonlinear 6-state model, Q = I on (Z, θ), R̄ = 1.25·I, onboard
limits on every move, input-disturbance EKF), the paper's tank test (surface → 1 m) in closed
loop. Every contender runs its own loop on the same plant and noise; the loops are stepped
together and the order of the contenders rotates every step (interleaved), each step timed in
CPU time (process time) and wall time; reported: medians.

Parts: (A) N = 50 and 200 at Nc = 8 and Nc = N, every contender; (B) growth with N from 25 to
400 at Nc = 8 and Nc = N; (C) where the time of an RTI step goes (records of the controller).
"""
# ruff: noqa: E402  (the thread limits below must be set before numpy is imported)

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.quiet import c_stdout_silenced
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.nmpc_study import PAPER_TANK_TEST
from mpc_casadi.delphin2.presets import CONTROL_PERIOD, ONBOARD_LIMITS
from mpc_casadi.nmpc import DisturbanceEKF, NMPCController, NMPCSettings

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "nmpc_delphin2"))
import dompc_peer  # the do-mpc peer of experiments/nmpc_delphin2
import hpipm_peer  # this experiment's plain RTI on CasADi's HPIPM plugin
import rockit_peer  # rockit + FATROP, when installed
from before import hpipm_v0, structured_v0  # the structured path before the speed work

R = 1.25
#: The toolkit's contenders: NMPCSettings overrides and the QP backend.
TOOLKIT = {
    # the condensed form pinned (the default formulation is "auto": see rti-auto)
    "rti": ({"solver": "rti", "formulation": "condensed"}, "qpsolvers:daqp"),
    "rti-compiled": ({"solver": "rti", "formulation": "condensed", "compile": True},
                     "qpsolvers:daqp"),
    "rti-structured": ({"solver": "rti", "formulation": "structured"}, "hpipm"),
    "rti-structured-compiled": ({"solver": "rti", "formulation": "structured",
                                 "compile": True}, "hpipm"),
    "rti-structured-plugin": ({"solver": "rti", "formulation": "structured"}, "hpipm"),
    "rti-structured-before": ({"solver": "rti", "formulation": "structured"}, "hpipm"),
    "rti-auto": ({"solver": "rti", "formulation": "auto"}, None),
    "sqp": ({"solver": "sqp", "formulation": "condensed"}, "qpsolvers:daqp"),
    "ipopt": ({"solver": "ipopt"}, None),
}


def uptime() -> str:
    """The machine's load, as ``uptime`` prints it."""
    try:
        proc = subprocess.run(["uptime"], capture_output=True, text=True, check=False)
        return proc.stdout.strip()
    except OSError:
        return "uptime unavailable"


class BeforeController(NMPCController):
    """The structured RTI as it was before the speed work (frozen copies in ``before/``)."""

    def _build(self, Z: np.ndarray, U: np.ndarray) -> tuple[Any, Any]:
        qp = self.structured.subproblem(Z, U, self._u)
        return qp, hpipm_v0.HpipmBackend(qp.template())


def toolkit_controller(name: str, N: int, Nc: int, test: Any,
                       **kw: Any) -> NMPCController:
    overrides, backend = TOOLKIT[name]
    model = delphin2_model(thruster_lag=True)
    s = NMPCSettings(Np=N, dt=CONTROL_PERIOD, Nc=Nc, output_weight=1.0, du_weight=R,
                     **overrides)
    backend_settings = None
    if name == "rti-structured-plugin":  # the new QP through CasADi's conic plugin
        from mpc_casadi.qp.solvers.hpipm_ import HpipmSettings

        backend_settings = HpipmSettings(direct=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ctrl = NMPCController(model, s, constraints=ONBOARD_LIMITS, backend=backend,
                              backend_settings=backend_settings, x0=test.initial_state(),
                              u0=test.initial_input(), estimator="input", record=True, **kw)
    if name == "rti-structured-before":
        ctrl.__class__ = BeforeController
        ctrl.structured = structured_v0.StructuredOCP(ctrl.ocp)
        ctrl.reset()
    return ctrl


def generated_c(N: int, Nc: int, test: Any) -> Any:
    """``rti-c``: the default RTI's step as generated C (``compile_nmpc``), called from Python.

    The same controller as ``rti`` (condensed, DAQP) but without the innovation gate
    (``FallbackSettings(max_innovation=inf)``), as it was first measured.
    """
    from mpc_casadi.codegen import compile_nmpc
    from mpc_casadi.shell.fallback import FallbackSettings

    ctrl = toolkit_controller("rti", N, Nc, test,
                              fallback=FallbackSettings(max_innovation=np.inf))
    return compile_nmpc(ctrl)


class PeerLoop:
    """A peer optimizer behind the toolkit's input-disturbance EKF (the same estimator)."""

    def __init__(self, kind: str, N: int, Nc: int, test: Any) -> None:
        model = delphin2_model(thruster_lag=True)
        self.ekf = DisturbanceEKF(model, CONTROL_PERIOD, "input", x0=test.initial_state())
        self.u = test.initial_input().copy()
        self.kind = kind
        if kind == "do-mpc":
            self.peer = dompc_peer.DoMPCPeer(model, CONTROL_PERIOD, N, output_weight=1.0,
                                             du_weight=R, constraints=ONBOARD_LIMITS,
                                             disturbance="input")
        elif kind == "rockit-fatrop":
            self.peer = rockit_peer.RockitPeer(model, CONTROL_PERIOD, N, output_weight=1.0,
                                               du_weight=R, constraints=ONBOARD_LIMITS)
        else:
            raise ValueError(kind)

    def make_step(self, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        self.ekf.correct(np.asarray(y, dtype=float))
        u, _ = self.peer.solve(self.ekf.x_hat, self.u, r, self.ekf.d_hat)
        u = ONBOARD_LIMITS.clamp(self.u, u - self.u)
        self.ekf.predict(u)
        self.u = u
        return u


def build(name: str, N: int, Nc: int, test: Any) -> Any:
    """A controller with ``make_step(y, r)``."""
    if name in TOOLKIT:
        return toolkit_controller(name, N, Nc, test)
    if name == "rti-c":
        return generated_c(N, Nc, test)
    if name == "hpipm-plugin":
        model = delphin2_model(thruster_lag=True)
        ekf = DisturbanceEKF(model, CONTROL_PERIOD, "input", x0=test.initial_state())
        return hpipm_peer.HpipmPluginRTI(model, ekf, CONTROL_PERIOD, N, Nc, 1.0, R,
                                         ONBOARD_LIMITS, test.initial_input())
    return PeerLoop(name, N, Nc, test)


def lockstep(names: list[str], N: int, Nc: int, test: Any, warmup: int = 3) -> dict[str, Any]:
    """Closed loops of every contender stepped together; per-step order rotated."""
    built = {}
    build_s = {}
    for name in names:
        t0 = time.perf_counter()
        with c_stdout_silenced():
            built[name] = build(name, N, Nc, test)
        build_s[name] = time.perf_counter() - t0
    sims = {n: test.simulator() for n in names}
    ys = {n: sims[n].measure() for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    wall: dict[str, list[float]] = {n: [] for n in names}
    depth: dict[str, list[float]] = {n: [] for n in names}
    for k in range(test.steps):
        r = test.setpoint(k * CONTROL_PERIOD)
        order = names[k % len(names):] + names[: k % len(names)]
        for n in order:
            c0, w0 = time.process_time(), time.perf_counter()
            with c_stdout_silenced():
                u = built[n].make_step(ys[n], r)
            w1, c1 = time.perf_counter(), time.process_time()
            if k >= warmup:
                cpu[n].append(c1 - c0)
                wall[n].append(w1 - w0)
            ys[n] = sims[n].make_step(u)
            depth[n].append(float(sims[n].x[0]))
    out = {}
    for n in names:
        ctrl = built[n]
        stat: dict[str, int] = {}
        for rec in getattr(ctrl, "log", []):
            stat[rec.status.value] = stat.get(rec.status.value, 0) + 1
        if not hasattr(ctrl, "log") and hasattr(ctrl, "counters"):  # rti-c: the C counters
            stat = {k: v for k, v in ctrl.counters.items() if k != "statuses" and v}
        out[n] = {"cpu_ms": 1e3 * float(np.median(cpu[n])),
                  "wall_ms": 1e3 * float(np.median(wall[n])),
                  "build_s": build_s[n], "statuses": stat, "final_depth_m": depth[n][-1],
                  "formulation": getattr(ctrl, "formulation", None)}
    ref = names[0]
    for n in names:
        out[n]["max_depth_diff_vs_" + ref + "_cm"] = 100 * float(
            np.max(np.abs(np.asarray(depth[n]) - np.asarray(depth[ref]))))
    out["_controllers"] = built
    return out


def auto_choice(N: int, Nc: int) -> str:
    """What ``formulation="auto"`` picks for this problem (Delphin2: nz = 8, nu = 2)."""
    from mpc_casadi.nmpc.structured import auto_formulation
    from mpc_casadi.qp.solvers.hpipm_ import hpipm_direct_available

    return auto_formulation(N, Nc, 8, 2, False, hpipm_direct_available())


def ratios(res: dict[str, Any], base: str, names: list[str]) -> dict[str, float]:
    """CPU-time ratios ``name / base``."""
    return {n: res[n]["cpu_ms"] / res[base]["cpu_ms"] for n in names if n in res and n != base}


def breakdown(ctrl: NMPCController) -> dict[str, float]:
    """Median per-step phases of a toolkit RTI from its records (wall time, ms)."""
    log = ctrl.log[3:]
    med = lambda v: 1e3 * float(np.median(v))  # noqa: E731
    prep = med([r.prep_time for r in log])
    fb = med([r.feedback_time for r in log])
    solve = med([r.solve_time for r in log])
    return {"preparation_ms": prep, "feedback_ms": fb, "qp_solve_incl_check_ms": solve,
            "feedback_other_ms": fb - solve}


def fmt_table(res: dict[str, Any], names: list[str]) -> list[str]:
    lines = [f"  {'contender':26s} {'CPU ms':>9s} {'wall ms':>9s}  statuses"]
    for n in names:
        if n not in res:
            continue
        r = res[n]
        st = r["statuses"] or "-"
        lines.append(f"  {n:26s} {r['cpu_ms']:9.3f} {r['wall_ms']:9.3f}  {st}"
                     + (f" ({r['formulation']})" if r.get("formulation") else ""))
    return lines


def versions() -> dict[str, str]:
    """Versions of CasADi (IPOPT, HPIPM and FATROP plugins), the QP packages and the peers."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"casadi": ca.__version__, "python": platform.python_version()}
    for pkg in ("qpsolvers", "daqp", "do-mpc", "rockit-meco"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short version (a few minutes)")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--parts", default="A,B,C")
    ap.add_argument("--contenders", default=None,
                    help="only these contenders (comma-separated, e.g. rti-c,do-mpc); part B's "
                    "default: rti,rti-structured,hpipm-plugin,ipopt")
    ap.add_argument("--cases", default=None,
                    help="part A: only these N/Nc cases (comma-separated N:Nc, e.g. 50:50,50:8)")
    ap.add_argument("--Ns", default=None, help="horizons of part B (comma-separated)")
    ap.add_argument("--modes", default="Nc=8,Nc=N", help="move modes of part B")
    args = ap.parse_args(argv)
    only = set(args.contenders.split(",")) if args.contenders else None
    parts = set(args.parts.split(","))
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    quick = args.quick
    lines = [f"# NMPC step speed, Delphin2 ({'quick' if quick else 'full'} run)",
             f"load at start: {uptime()}", f"versions: {versions()}"]
    result: dict[str, Any] = {"versions": versions(), "uptime_start": uptime()}
    peers = ["hpipm-plugin"]
    if dompc_peer.available():
        peers.append("do-mpc")
    else:
        lines.append(f"do-mpc skipped: {dompc_peer.INSTALL_HINT}")
    if rockit_peer.available():
        peers.append("rockit-fatrop")
    else:
        lines.append(f"rockit + FATROP skipped: {rockit_peer.INSTALL_HINT}")
    if "A" in parts:
        test = replace(PAPER_TANK_TEST, duration=2.5 if quick else 6.0)
        lines += ["", "## A: every contender, interleaved (medians of per-step CPU / wall time)"]
        cases = [(50, 8), (50, 50)] if quick else [(50, 8), (50, 50), (200, 8), (200, 200)]
        if args.cases:
            cases = [tuple(int(v) for v in c.split(":")) for c in args.cases.split(",")]
        result["A"] = {}
        for N, Nc in cases:
            names = ["rti", "rti-structured", "rti-auto", "sqp", "ipopt", "hpipm-plugin"]
            if not quick or N == 50:
                names[1:1] = ["rti-compiled", "rti-structured-compiled", "rti-c"]
            names += [p for p in peers if p != "hpipm-plugin" and Nc == N]
            if only is not None:
                names = [n for n in names if n in only]
            if not names:
                continue
            res = lockstep(names, N, Nc, test)
            ctrls = res.pop("_controllers")
            rat = {base: ratios(res, base, names) for base in names if base.startswith("rti")}
            result["A"][f"N={N},Nc={Nc}"] = {"results": res, "ratios": rat, "uptime": uptime()}
            lines += ["", f"### N = {N}, Nc = {Nc} ({test.steps} steps; load: {uptime()})"]
            lines += fmt_table(res, names)
            for base in ("rti", "rti-compiled", "rti-structured", "rti-auto", "rti-c"):
                if base in rat:
                    lines.append(f"  ratios to {base} (CPU): " + ", ".join(
                        f"{k} {v:.1f}×" for k, v in rat[base].items()))
            if "C" in parts and N == 50:
                for base in ("rti", "rti-structured", "rti-compiled"):
                    if base in ctrls and ctrls[base].log:
                        b = breakdown(ctrls[base])
                        result.setdefault("C", {})[f"{base} N={N},Nc={Nc}"] = b
                        lines.append(f"  where a {base} step goes (wall ms): " + ", ".join(
                            f"{k} {v:.3f}" for k, v in b.items()))
    if "B" in parts:
        test = replace(PAPER_TANK_TEST, duration=1.5 if quick else 3.0)
        Ns = [25, 50, 100] if quick else [25, 50, 100, 200, 400]
        if args.Ns:
            Ns = [int(v) for v in args.Ns.split(",")]
        lines += ["", "## B: growth with N (CPU ms per step, medians)"]
        names = (args.contenders or "rti,rti-structured,hpipm-plugin,ipopt").split(",")
        result["B"] = {}
        for mode in args.modes.split(","):
            lines.append(f"  {mode}: " + " ".join(f"{n:>15s}" for n in names))
            for N in Ns:
                Nc = 8 if mode == "Nc=8" else N
                res = lockstep(names, N, Nc, test)
                res.pop("_controllers")
                result["B"][f"N={N},{mode}"] = res
                lines.append(f"  N={N:<4d}   " + " ".join(
                    f"{res[n]['cpu_ms']:15.3f}" for n in names)
                    + f"   auto→{auto_choice(N, Nc)}")
        lines.append(f"  load at end of B: {uptime()}")
    lines.append(f"load at end: {uptime()}")
    result["uptime_end"] = uptime()
    text = "\n".join(lines)
    print(text)
    (out / "summary.txt").write_text(text + "\n")
    (out / "results.json").write_text(json.dumps(result, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
