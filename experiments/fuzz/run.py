"""Fuzz the MPC controller: random measurements, set-points and forced solver failures per backend.

For every available QP backend (or those given with ``--backends``), ``--steps`` controller steps
are run in episodes of ``--episode`` steps. Each episode draws a random small tuning (Np ≤ 15,
Nc ≤ 4, log-uniform input weight, condensed or sparse, constrained moves all or first, default
or onboard fallback, innovation gate 1e3 (default) / 5 / 0.5) on the linear 4-state Delphin2
model with the onboard thrust limits, and a failure rate for the injected solver faults. Each
step feeds a measurement that is plausible, NaN, ±inf, huge (±10^1…10^308), a spike, or (1 %)
of the wrong shape, and a set-point that is plausible, NaN/inf or large (±10^1…10^4; larger
finite set-points are not gated by the library and make ProxQP stall, see README). A wrapper
around the
backend's ``_solve`` injects faults: NaN x, a native "solved" or "max_iter" with constraint-
violating x, infinite x, x of the wrong length, x = None, or an exception of a random type.

Counted per backend: step sources, statuses, invalid inputs, amplitude/rate violations and
internal-input mismatches (must be 0), exceptions escaping ``make_step`` (must be 0; the
DimensionError documented for a wrong shape is counted separately). Small horizons keep a step
at ~0.1–1 ms so 10⁵ steps per backend take seconds to minutes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mpc_casadi.core.errors import DimensionError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.shell.fallback import FallbackSettings

FAULTS = (
    "nan_x",
    "solved_violating",
    "max_iter_violating",
    "inf_x",
    "wrong_length",
    "none_x",
    "raise",
)
EXCEPTIONS = (ValueError, TypeError, KeyError, RuntimeError, ZeroDivisionError, IndexError)


@contextlib.contextmanager
def quiet_c_stdout(enabled: bool):
    """Send file descriptor 1 to /dev/null (C solvers that print on every solve)."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(devnull)
        os.close(saved)


def inject_faults(backend, rng: np.random.Generator, rate: float, counts: Counter) -> None:
    """Wrap ``backend._solve`` so that a fraction ``rate`` of solves return a fault."""
    original = backend._solve

    def faulty():
        if rng.random() >= rate:
            return original()
        fault = FAULTS[rng.integers(len(FAULTS))]
        counts[fault] += 1
        n = backend.problem.n
        if fault == "raise":
            raise EXCEPTIONS[rng.integers(len(EXCEPTIONS))]("injected fault")
        if fault == "nan_x":
            return QPSolution(np.full(n, np.nan), SolverStatus.NUMERICAL_ERROR, backend.name)
        if fault == "inf_x":
            return QPSolution(np.full(n, np.inf), SolverStatus.SOLVED, backend.name)
        if fault == "wrong_length":
            return QPSolution(np.zeros(n + 1), SolverStatus.SOLVED, backend.name)
        if fault == "none_x":
            return QPSolution(None, SolverStatus.SOLVED, backend.name)  # type: ignore[arg-type]
        sol = original()
        x = np.asarray(sol.x, dtype=float) + rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(0, 6)
        status = SolverStatus.SOLVED if fault == "solved_violating" else SolverStatus.MAX_ITER
        return QPSolution(x, status, backend.name, z=sol.z, y=sol.y, z_box=sol.z_box)

    backend._solve = faulty


def random_controller(backend: str, rng: np.random.Generator, plant, limits) -> MPCController:
    """A controller with a random small tuning and fallback."""
    Np = int(rng.integers(2, 16))
    Nc = int(rng.integers(1, min(Np, 4) + 1))
    formulation = "sparse" if rng.random() < 0.2 else "condensed"
    if formulation == "sparse":
        Np = min(Np, 8)
        Nc = min(Nc, Np)
    s = MPCSettings(
        Np,
        Nc,
        du_weight=float(10.0 ** rng.uniform(-1, 2)),
        constrained_moves=None if rng.random() < 0.5 else 1,
        formulation=formulation,
    )
    gate = [1e3, 5.0, 0.5][rng.integers(3)]  # library default, onboard-style, tight
    base = FallbackSettings.onboard() if rng.random() < 0.5 else FallbackSettings()
    fallback = FallbackSettings(
        accept=base.accept, max_primal_residual=base.max_primal_residual, max_innovation=gate
    )
    u0 = rng.uniform(limits.u_min, limits.u_max)
    return MPCController(plant, s, limits, backend=backend, u0=u0, fallback=fallback)


def random_measurement(rng: np.random.Generator, y_true: np.ndarray) -> tuple[object, bool]:
    """Return ``(y, wrong_shape)``."""
    p = rng.random()
    y = y_true + 0.01 * rng.standard_normal(2)
    if p < 0.70:
        return y, False
    if p < 0.78:
        y[rng.integers(2)] = np.nan
        if rng.random() < 0.5:
            y[:] = np.nan
        return y, False
    if p < 0.82:
        y[rng.integers(2)] = rng.choice([np.inf, -np.inf])
        return y, False
    if p < 0.90:
        y[rng.integers(2)] = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(1, 308)
        return y, False
    if p < 0.99:
        y[0] += rng.uniform(-10.0, 10.0)
        return y, False
    return rng.standard_normal(int(rng.choice([1, 3]))), True


def random_setpoint(rng: np.random.Generator, r_nominal: np.ndarray) -> np.ndarray:
    p = rng.random()
    r = r_nominal.copy()
    if p < 0.03:
        r[rng.integers(2)] = rng.choice([np.nan, np.inf, -np.inf])
    elif p < 0.05:
        r[rng.integers(2)] = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(1, 4)
    elif p < 0.07:  # absurd finite set-points (a ±1e300 demand stalled ProxQP for 26–78 s)
        r[rng.integers(2)] = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(4, 308)
    return r


def fuzz_backend(args: tuple[str, int, int, int, int]) -> dict:
    """Run the fuzz loop for one backend; return its counts."""
    backend, steps, episode, seed, position = args
    from mpc_casadi.delphin2 import delphin2_linear, hover_trim
    from mpc_casadi.delphin2.presets import ONBOARD_LIMITS

    plant = delphin2_linear(variant="paper", thruster_lag=False).discretize(0.1)
    _, u_trim = hover_trim(thruster_lag=False)
    lim = ONBOARD_LIMITS
    rng = np.random.default_rng([seed, sum(map(ord, backend))])
    sources: Counter = Counter()
    statuses: Counter = Counter()
    faults: Counter = Counter()
    exceptions: Counter = Counter()
    out = Counter()
    step_max = 0.0
    t0 = time.perf_counter()
    bar = tqdm(total=steps, desc=f"{backend:>20}", position=position, leave=True, mininterval=1.0)
    done = 0
    with quiet_c_stdout(True):
        while done < steps:
            n = min(episode, steps - done)
            ctrl = random_controller(backend, rng, plant, lim)
            ctrl.record = False
            inject_faults(ctrl.backend, rng, float(rng.choice([0.0, 0.05, 0.3])), faults)
            x = np.array([rng.uniform(0, 4), 0.0, rng.uniform(-0.2, 0.2), 0.0])
            r_nom = np.array([rng.uniform(-0.5, 5.0), rng.uniform(-0.2, 0.2)])
            u_prev = ctrl.u
            before = ctrl.counters
            burst_left, burst_word = 0, 0.0
            for k in range(n):
                if k % 200 == 199:
                    r_nom = np.array([rng.uniform(-0.5, 5.0), rng.uniform(-0.2, 0.2)])
                y, wrong_shape = random_measurement(rng, plant.C @ x)
                if burst_left == 0 and rng.random() < 0.005:  # a burst of identical garbage
                    burst_left = int(rng.integers(10, 25))
                    burst_word = rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(1, 308)
                if burst_left > 0 and not wrong_shape:
                    burst_left -= 1
                    y = np.array([burst_word, y[1]])
                r = random_setpoint(rng, r_nom)
                ts = time.perf_counter()
                try:
                    u = ctrl.make_step(y, r)
                except DimensionError as exc:
                    if wrong_shape:
                        out["dimension_error_for_wrong_shape"] += 1
                    else:
                        exceptions[f"DimensionError: {exc}"[:120]] += 1
                    continue
                except Exception as exc:
                    exceptions[f"{type(exc).__name__}: {exc}"[:120]] += 1
                    ctrl.reset()
                    u_prev = ctrl.u
                    continue
                step_max = max(step_max, time.perf_counter() - ts)
                if wrong_shape:
                    exceptions["wrong shape accepted without DimensionError"] += 1
                out["steps"] += 1
                if not np.all(np.isfinite(u)):
                    out["non_finite_u"] += 1
                    u = np.where(np.isfinite(u), u, u_prev)
                du = u - u_prev
                if np.any(u < lim.u_min - 1e-12) or np.any(u > lim.u_max + 1e-12):
                    out["amplitude_violations"] += 1
                if np.any(du < lim.du_min - 1e-12) or np.any(du > lim.du_max + 1e-12):
                    out["rate_violations"] += 1
                if not np.array_equal(ctrl.u, u):
                    out["internal_input_mismatch"] += 1
                x = plant.A @ x + plant.B @ (u - u_trim)
                if not np.all(np.abs(x) < 1e3):  # the plant drifted away open-loop: restart it
                    x = np.array([1.0, 0.0, 0.0, 0.0])
                    out["plant_restarts"] += 1
                u_prev = u
            c = ctrl.counters if ctrl.counters is not before else before
            for src in ("qp", "shifted_plan", "hold"):
                sources[src] += getattr(c, src)
            statuses.update(c.statuses)
            out["invalid_measurement"] += c.invalid_measurement
            out["invalid_setpoint"] += c.invalid_setpoint
            out["reacquired"] += c.reacquired
            out["cold_retries"] += c.cold_retries
            done += n
            bar.update(n)
    bar.close()
    elapsed = time.perf_counter() - t0
    return {
        "backend": backend,
        "steps_requested": steps,
        "steps_completed": out.pop("steps", 0),
        "seconds": elapsed,
        "us_per_step": 1e6 * elapsed / max(steps, 1),
        "max_step_ms": 1e3 * step_max,
        "sources": dict(sources),
        "statuses": dict(statuses),
        "faults_injected": dict(faults),
        "exceptions": dict(exceptions),
        "exceptions_total": sum(exceptions.values()),
        "violations_total": out["amplitude_violations"]
        + out["rate_violations"]
        + out["internal_input_mismatch"]
        + out["non_finite_u"],
        **{k: int(v) for k, v in out.items()},
    }


def main(argv: list[str] | None = None) -> int:
    """Fuzz every backend and print the counts."""
    from mpc_casadi.qp.solvers import available_backends

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100_000, help="controller steps per backend")
    ap.add_argument("--episode", type=int, default=1000, help="steps per random controller")
    ap.add_argument("--backends", nargs="*", default=None, help="default: all available")
    ap.add_argument("--jobs", type=int, default=2, help="backends fuzzed in parallel")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args(argv)
    backends = args.backends or available_backends()
    work = [(b, args.steps, args.episode, args.seed, i % args.jobs) for i, b in enumerate(backends)]
    args.out.mkdir(parents=True, exist_ok=True)
    partial = args.out / "partial"
    partial.mkdir(exist_ok=True)

    def keep(result: dict) -> dict:  # each backend's counts survive an interrupted campaign
        name = result["backend"].replace(":", "_")
        (partial / f"{name}.json").write_text(json.dumps(result, indent=2))
        return result

    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            futures = [pool.submit(fuzz_backend, w) for w in work]
            results = [keep(f.result()) for f in futures]
    else:
        results = [keep(fuzz_backend(w)) for w in work]
    (args.out / "counts.json").write_text(json.dumps(results, indent=2))
    lines = [
        f"steps per backend: {args.steps}, episode: {args.episode}, seed: {args.seed}",
        "| backend | steps | s | µs/step | max step ms | qp | shifted | hold | invalid y | "
        "invalid r | faults | violations | exceptions |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        s = r["sources"]
        lines.append(
            f"| {r['backend']} | {r['steps_completed']} | {r['seconds']:.0f} | "
            f"{r['us_per_step']:.0f} | {r['max_step_ms']:.1f} | {s.get('qp', 0)} | "
            f"{s.get('shifted_plan', 0)} | "
            f"{s.get('hold', 0)} | {r['invalid_measurement']} | {r['invalid_setpoint']} | "
            f"{sum(r['faults_injected'].values())} | {r['violations_total']} | "
            f"{r['exceptions_total']} |"
        )
    text = "\n".join(lines)
    print(text)
    for r in results:
        print(f"\n{r['backend']}: statuses {r['statuses']}")
        if r["exceptions"]:
            print(f"  EXCEPTIONS: {r['exceptions']}")
    (args.out / "summary.txt").write_text(text + "\n")
    bad = sum(r["exceptions_total"] + r["violations_total"] for r in results)
    print(f"\ntotal violations + exceptions over all backends: {bad}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
