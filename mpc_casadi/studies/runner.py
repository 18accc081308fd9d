"""One study case on a worker: controller and plant built from its parameters, run, one row."""

from __future__ import annotations

import os
import socket
import threading
import time
import traceback
from collections.abc import Mapping
from functools import lru_cache
from typing import Any

import numpy as np

from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.delphin2.model import delphin2_linear
from mpc_casadi.delphin2.presets import CONTROL_PERIOD, ONBOARD_FALLBACK, ONBOARD_LIMITS
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.sim.metrics import step_metrics
from mpc_casadi.studies.factory import controller_for_step, cpu_split, resolve_factory
from mpc_casadi.studies.plant import case_simulator, linearised_plant, plant_parameters
from mpc_casadi.studies.spec import DELPHIN2_CONTROLLER_KEYS, case_id, case_seed

SEGMENT_METRICS: dict[str, str] = {
    "overshoot_pct": "float64",
    "overshoot_measured_pct": "float64",
    "settling_s": "float64",
    "final_depth_m": "float64",
    "final_pitch_deg": "float64",
    "max_pitch_deg": "float64",
    "stable": "bool",
}
"""The paper's step metrics (:mod:`mpc_casadi.sim.metrics`), per set-point segment; segment 0 has
these names, later segments the prefix ``seg<k>_``."""

CASE_METRICS: dict[str, str] = {
    "at_limit_pct": "float64",
    "at_amplitude_limit_pct": "float64",
    "at_rate_limit_pct": "float64",
    "rate_reversals": "int64",
    "limit_violations": "int64",
    "max_iterations": "int64",
    "mean_iterations": "float64",
    "hildreth_active_pct": "float64",
    "qp_steps_pct": "float64",
    "fallback_steps": "int64",
    "non_solved_steps": "int64",
    "max_abs_depth_m": "float64",
    "spectral_radius": "float64",
    "median_step_us": "float64",
    "p99_step_us": "float64",
    "max_step_us": "float64",
    "controller_step": "string",
    "controller_cpu_s": "float64",
    "plant_cpu_s": "float64",
    "run_s": "float64",
    "cpu_s": "float64",
    "worker": "string",
}
"""Limit activity, solver statistics, the unconstrained closed-loop spectral radius (NaN unless
the study asks for poles) and timing of one case."""

TIMING_COLUMNS = (
    "median_step_us", "p99_step_us", "max_step_us", "controller_cpu_s", "plant_cpu_s", "run_s",
    "cpu_s", "worker",
)
"""Columns that depend on where and when a case ran (everything else is reproducible)."""

RATE_CHATTER = "rate_reversals"
"""Count of samples where an input hits its rate limit in the direction opposite to the previous
sample's, also at the limit (bang-bang chatter of the thrust rate)."""


@lru_cache(maxsize=16)
def _controller_model(linearisation: str, thruster_lag: bool) -> LinearModel:
    """The controller's discrete model (nominal vehicle), cached per worker process."""
    return delphin2_linear(
        None, variant=linearisation, thruster_lag=thruster_lag
    ).discretize(CONTROL_PERIOD)


TUNING_KEYS = DELPHIN2_CONTROLLER_KEYS


def _tuning_key(p: Mapping[str, Any]) -> tuple[Any, ...]:
    return tuple(p.get(k) for k in TUNING_KEYS)


SOLVED = SolverStatus.SOLVED


_LOCAL = threading.local()  # one controller cache per worker thread (threads scheduler)


def case_controller(p: Mapping[str, Any]) -> MPCController:
    """The controller of a case, built once per tuning and worker.

    Cases that differ only in the plant, sensors or scenario reuse it after
    :meth:`MPCController.reset` (the rows are the same as with a new controller: tested).
    """
    cache: dict[tuple[Any, ...], MPCController] = _LOCAL.__dict__.setdefault("controllers", {})
    key = _tuning_key(p)
    ctrl = cache.get(key)
    if ctrl is None:
        ctrl = build_controller(p)
        if len(cache) >= 32:
            cache.clear()
        cache[key] = ctrl
    else:
        ctrl.reset()
    return ctrl


def build_controller(p: Mapping[str, Any]) -> MPCController:
    """The Delphin2 MPC of a case (nominal model; as :func:`delphin2_controller` builds it)."""
    r = [p.get("r_T0", p["r"]), p.get("r_T1", p["r"])]
    cm = int(p["constrained_moves"])
    settings = MPCSettings(
        int(p["Np"]),
        int(p["Nc"]),
        du_weight=r,
        output_weight=[p["q_depth"], p["q_pitch"]],
        constrained_moves=None if cm == 0 else cm,
    )
    backend_settings = None
    if p["backend"] == "hildreth":
        from mpc_casadi.qp.solvers.hildreth import HildrethSettings

        backend_settings = HildrethSettings.paper()
    return MPCController(
        _controller_model(p["linearisation"], bool(p["thruster_lag"])),
        settings,
        ONBOARD_LIMITS,
        backend=p["backend"],
        backend_settings=backend_settings,
        u0=ONBOARD_LIMITS.u_min,
        fallback=ONBOARD_FALLBACK,
    )


def _setpoint_index(times: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.searchsorted(times, t + 1e-9, side="right") - 1


def run_case(params: Mapping[str, Any], settings: Mapping[str, Any]) -> dict[str, Any]:
    """Run one case and return its row; an exception becomes a row with ``error`` set."""
    params = dict(params)
    row: dict[str, Any] = {"case_id": case_id(params | {"_settings": dict(settings)})}
    row["case_seed"] = case_seed(params)
    row |= params
    row["error"] = ""
    t_start = time.perf_counter()
    cpu_start = time.thread_time()
    try:
        if settings.get("factory") is None:
            row |= _simulate(params, settings, row["case_seed"])
        else:
            factory = resolve_factory(settings["factory"])
            p = params | {"case_seed": row["case_seed"]}
            row |= factory.run(p, settings, row["case_seed"])
    except Exception as exc:  # a failing case is a row, never a crashed study
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=3)
    row["run_s"] = time.perf_counter() - t_start
    row["cpu_s"] = time.thread_time() - cpu_start
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    cpu_split(row)
    return row


def run_cases(jobs: list[tuple[dict[str, Any], dict[str, Any]]]) -> list[dict[str, Any]]:
    """Run a batch of ``(params, settings)`` cases (the unit of work sent to a worker)."""
    return [run_case(p, s) for p, s in jobs]


def _simulate(p: dict[str, Any], s: Mapping[str, Any], seed: int) -> dict[str, Any]:
    py_ctrl = case_controller(p)
    ctrl, step_kind = controller_for_step(
        py_ctrl, s.get("controller_step", "python"), _tuning_key(p), s.get("compile_keys", ())
    )
    plant_p = plant_parameters(p)
    sim = case_simulator(
        plant_p,
        depth_noise=float(p["depth_noise"]),
        pitch_noise_deg=float(p["pitch_noise_deg"]),
        depth_offset=float(p["depth_offset"]),
        seed=seed,
        u0=ctrl.u,
        plant_step=s["plant_step"],
    )
    seq = [tuple(v) for v in s["setpoints"]] or [(0.0, float(p["target_depth"]), 0.0)]
    times = np.array([v[0] for v in seq])
    refs = np.array([[v[1], np.deg2rad(v[2])] for v in seq])
    steps = round(float(s["duration"]) / CONTROL_PERIOD)
    nu = py_ctrl.nu
    y_true = np.empty((steps, 2))
    y_meas = np.empty((steps, 2))
    u_log = np.empty((steps, nu))
    du_log = np.empty((steps, nu))
    iters = np.zeros(steps, dtype=np.int64)
    step_t = np.empty(steps)
    n_qp = n_bad = 0
    t_grid = np.arange(steps) * CONTROL_PERIOD
    idx = _setpoint_index(times, t_grid)
    y = sim.measure()
    clock = time.perf_counter  # vDSO, ~0.1 µs: read around every step (see CPU_SPLIT_NOTE)
    ctrl_wall = plant_wall = 0.0
    for k in range(steps):
        r = refs[idx[k]]
        u_prev = ctrl.u
        c0 = clock()
        u = ctrl.make_step(y, r)
        c1 = clock()
        rec = ctrl.log[-1]
        y_true[k] = sim.output()
        y_meas[k] = y
        u_log[k] = u
        du_log[k] = u - u_prev
        iters[k] = rec.iterations
        step_t[k] = rec.step_time
        n_qp += rec.source == "qp"
        n_bad += rec.status is not SOLVED
        c2 = clock()
        y = sim.make_step(u)
        plant_wall += clock() - c2
        ctrl_wall += c1 - c0
    out: dict[str, Any] = {}
    start_depth = 0.0
    for i in range(len(seq)):
        sel = idx == i
        prefix = "" if i == 0 else f"seg{i}_"
        target = float(refs[i, 0])
        out |= _segment_metrics(
            t_grid[sel], y_true[sel], y_meas[sel] - np.array([p["depth_offset"], 0.0]),
            start_depth, target, prefix,
        )
        start_depth = target
    c = py_ctrl.constraints
    tol = 1e-9
    at_amp = (u_log <= c.u_min + tol) | (u_log >= c.u_max - tol)
    at_hi, at_lo = du_log >= c.du_max - tol, du_log <= c.du_min + tol
    reversals = int(np.count_nonzero((at_hi[1:] & at_lo[:-1]) | (at_lo[1:] & at_hi[:-1])))
    viol = (u_log < c.u_min - tol) | (u_log > c.u_max + tol)
    viol |= (du_log < c.du_min - tol) | (du_log > c.du_max + tol)
    out |= {
        "at_limit_pct": 100.0 * float(np.mean(np.any(at_amp | at_hi | at_lo, axis=1))),
        "at_amplitude_limit_pct": 100.0 * float(np.mean(np.any(at_amp, axis=1))),
        "at_rate_limit_pct": 100.0 * float(np.mean(np.any(at_hi | at_lo, axis=1))),
        "rate_reversals": reversals,
        "limit_violations": int(np.count_nonzero(np.any(viol, axis=1))),
        "max_iterations": int(iters.max()),
        "mean_iterations": float(iters.mean()),
        "hildreth_active_pct": 100.0 * float(np.mean(iters > 0)),
        "qp_steps_pct": 100.0 * n_qp / steps,
        "fallback_steps": steps - n_qp,
        "non_solved_steps": n_bad,
        "max_abs_depth_m": float(np.max(np.abs(y_true[:, 0]))),
        "spectral_radius": float("nan"),
        "median_step_us": 1e6 * float(np.median(step_t)),
        "p99_step_us": 1e6 * float(np.percentile(step_t, 99)),
        "max_step_us": 1e6 * float(np.max(step_t)),
        "controller_step": step_kind,
        "_controller_wall_s": ctrl_wall,
        "_plant_wall_s": plant_wall,
    }
    if s.get("poles"):
        from mpc_casadi.studies.poles import spectral_radius

        out["spectral_radius"] = spectral_radius(py_ctrl, linearised_plant(plant_p))
    return out


def _segment_metrics(
    t: np.ndarray, y: np.ndarray, y_meas: np.ndarray, start: float, target: float, prefix: str
) -> dict[str, Any]:
    nan = float("nan")
    res = {
        f"{prefix}final_depth_m": float(y[-1, 0]),
        f"{prefix}final_pitch_deg": float(np.rad2deg(y[-1, 1])),
        f"{prefix}max_pitch_deg": float(np.rad2deg(np.max(np.abs(y[:, 1])))),
    }
    if target == start or t.size < 2:  # no depth step in this segment
        return res | {
            f"{prefix}overshoot_pct": nan,
            f"{prefix}overshoot_measured_pct": nan,
            f"{prefix}settling_s": nan,
            f"{prefix}stable": bool(np.all(np.isfinite(y))),
        }
    m = step_metrics(t, y[:, 0], start, target)
    mm = step_metrics(t, y_meas[:, 0], start, target)
    return res | {
        f"{prefix}overshoot_pct": m.overshoot_pct,
        f"{prefix}overshoot_measured_pct": mm.overshoot_pct,
        f"{prefix}settling_s": m.settling_time,
        f"{prefix}stable": m.stable,
    }


def result_columns(n_segments: int) -> dict[str, str]:
    """Metric columns (name → Arrow type name) of a study with ``n_segments`` set-points."""
    cols = dict(SEGMENT_METRICS)
    for i in range(1, n_segments):
        cols |= {f"seg{i}_{k}": v for k, v in SEGMENT_METRICS.items()}
    return cols | CASE_METRICS
