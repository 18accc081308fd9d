"""Delphin2 tank tests with the linear MPC features: terminal cost, Laguerre, preview."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.delphin2.presets import (
    CONTROL_PERIOD,
    Delphin2Tuning,
    delphin2_controller,
    tank_simulator,
)
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.sim.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.sim.metrics import step_metrics


def feature_controller(tuning: Delphin2Tuning, **settings_changes: Any) -> MPCController:
    """The Delphin2 controller of ``tuning`` with some :class:`MPCSettings` fields changed.

    Everything else (model, limits, Hildreth paper settings, onboard fallback, initial input)
    is the preset's, so the change is the only difference.
    """
    base = delphin2_controller(tuning)
    if not settings_changes:
        return base
    settings = dataclasses.replace(base.settings, **settings_changes)
    return MPCController(
        base.plant,
        settings,
        base.constraints,
        backend=base.backend_name,
        backend_settings=base.backend.settings,
        fallback=base.fallback,
        u0=base.initial_input,
    )


@dataclass(frozen=True)
class TankRun:
    """One tank test: the closed-loop record and its step metrics on the true depth."""

    result: ClosedLoopResult
    overshoot_pct: float
    settling_s: float
    stable: bool
    final_pitch_deg: float
    median_step_us: float
    max_iterations: int
    thrust_activity: float  # Σ |ΔT| over the run, N


def tank_test(
    ctrl: MPCController,
    duration: float = 60.0,
    target: float = 1.0,
    setpoint: Callable[[float], np.ndarray] | None = None,
    seed: int = 0,
) -> TankRun:
    """Surface → ``target`` depth on the nonlinear plant (or along ``setpoint(t)``)."""
    sim = tank_simulator(seed=seed, u0=ctrl.u)
    steps = round(duration / CONTROL_PERIOD)
    r: Any = setpoint if setpoint is not None else [target, 0.0]
    res = run_closed_loop(ctrl, sim, r, steps)
    m = step_metrics(res.t, res.y_true[:, 0], 0.0, target)
    return TankRun(
        result=res,
        overshoot_pct=m.overshoot_pct,
        settling_s=m.settling_time,
        stable=m.stable,
        final_pitch_deg=float(np.rad2deg(res.y_true[-1, 1])),
        median_step_us=float(np.median(res.step_time) * 1e6),
        max_iterations=int(res.iterations.max()),
        thrust_activity=float(np.abs(res.du).sum()),
    )


def unconstrained_spectral_radius(ctrl: MPCController) -> float:
    """Largest |pole| of the augmented model under the unconstrained receding-horizon law.

    With the observer designed separately the closed loop on the controller's own model has
    these poles plus the observer's (separation principle); > 1 means the linear loop diverges.
    """
    f = ctrl.formulation
    n = f.n_du
    Kx = np.linalg.solve(f.hard_E, f.Fq[:n])
    if f.T is not None:
        Kx = f.T @ Kx
    aug = f.augmented
    return float(np.max(np.abs(np.linalg.eigvals(aug.A - aug.B @ Kx[: ctrl.nu]))))


def survey_profile(t: float) -> float:
    """A survey depth pattern (m): 1 m step, hold, ramp to 2 m, hold, step to 1.5 m, ramp up."""
    if t < 5.0:
        return 0.0
    if t < 30.0:
        return 1.0
    if t < 50.0:
        return 1.0 + (t - 30.0) / 20.0
    if t < 70.0:
        return 2.0
    if t < 95.0:
        return 1.5
    return max(0.5, 1.5 - (t - 95.0) / 25.0)


def preview_of(profile: Callable[[float], float], Np: int) -> Callable[[float], np.ndarray]:
    """A reference preview r(t) of shape (Np, 2): the profile at t + dt … t + Np·dt, pitch 0."""

    def r(t: float) -> np.ndarray:
        depth = [profile(t + (i + 1) * CONTROL_PERIOD) for i in range(Np)]
        return np.column_stack([depth, np.zeros(Np)])

    return r


def constant_of(profile: Callable[[float], float]) -> Callable[[float], np.ndarray]:
    """The same profile given as a constant set-point at each sample (no preview)."""

    def r(t: float) -> np.ndarray:
        return np.array([profile(t), 0.0])

    return r
