"""Delphin2 closed-loop traces for C verification: record a Python run, replay it through C."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import one_of

SCENARIOS = ("step", "stress")


@dataclass(frozen=True)
class Trace:
    """What the Python controller saw and did, step by step.

    ``y`` and ``r`` are exactly the arguments of each ``make_step`` (NaN where the scenario
    injected a bad value); ``u`` the applied inputs; ``statuses``/``sources``/``iterations`` the
    step records.
    """

    y: np.ndarray
    r: np.ndarray
    u: np.ndarray
    statuses: list[str]
    sources: list[str]
    iterations: np.ndarray
    reacquired: int = 0
    invalid_measurements: int = 0


def stress_setpoint(t: float) -> list[float]:
    """Depth/pitch set-point steps every 8 s, and a NaN set-point for 0.3 s at t = 20 s."""
    k = int(t // 8.0)
    depth = [2.5, 0.3, 3.0, 1.0, 0.0, 2.0, 0.5, 1.5][k % 8]
    pitch = float(np.deg2rad([0, 10, -10, 0, 5, -5, 0, 8][k % 8]))
    if 20.0 <= t < 20.35:
        return [float("nan"), 0.0]
    return [depth, pitch]


def stress_measurements(k: int, y: np.ndarray) -> np.ndarray:
    """Corrupt the depth measurement: NaN, spikes and a jump.

    NaN every 37 steps and for four steps at k = 100, +3 m spikes at k = 150, 151 and a +2 m
    sensor offset for 30 steps from k = 400 (a jump the gate must re-acquire).
    """
    y = np.asarray(y, dtype=float).copy()
    if k % 37 == 5 or 100 <= k < 104:
        y[0] = np.nan
    elif k in (150, 151):
        y[0] += 3.0
    elif 400 <= k < 430:
        y[0] += 2.0
    return y


def record(controller: Any, steps: int = 600, scenario: str = "step", seed: int = 0) -> Trace:
    """Run the Delphin2 tank closed loop with ``controller`` and record the trace.

    ``scenario="step"``: the set-point [1 m, 0 rad] (the acceptance run); ``"stress"``: set-point
    steps, NaN set-points and depth dropouts (:func:`stress_setpoint`, :func:`stress_measurements`).
    """
    from mpc_casadi.delphin2.presets import tank_simulator
    from mpc_casadi.sim.closed_loop import run_closed_loop

    one_of(scenario, "scenario", SCENARIOS)
    controller.reset()
    sim = tank_simulator(seed=seed)
    if scenario == "step":
        res = run_closed_loop(controller, sim, [1.0, 0.0], steps)
    else:
        res = run_closed_loop(
            controller, sim, stress_setpoint, steps, measurement_filter=stress_measurements
        )
    cnt = controller.counters
    return Trace(
        res.y_meas, res.r, res.u, list(res.statuses), list(res.sources), res.iterations,
        int(cnt.reacquired), int(cnt.invalid_measurement),
    )


def replay(compiled: Any, trace: Trace) -> dict[str, Any]:
    """Feed a trace's measurements and set-points to a compiled (or Python) controller."""
    compiled.reset()
    u, st, src, it = [], [], [], []
    for yk, rk in zip(trace.y, trace.r, strict=True):
        u.append(compiled.make_step(yk, rk))
        st.append(compiled.status.value)
        src.append(compiled.source)
        it.append(compiled.iterations)
    return {"u": np.array(u), "statuses": st, "sources": src, "iterations": np.array(it)}


def errors(u: np.ndarray, u_ref: np.ndarray) -> tuple[float, float]:
    """Return (max abs error, max relative error) with |u_ref| floored at 1e-12."""
    u = np.asarray(u, dtype=float)
    u_ref = np.asarray(u_ref, dtype=float)
    if u.shape != u_ref.shape:
        raise ValidationError(f"shapes differ: {u.shape} vs {u_ref.shape}")
    d = np.abs(u - u_ref)
    return float(d.max()), float((d / np.maximum(np.abs(u_ref), 1e-12)).max())
