"""Case factories: what builds a study case's controller and plant, and the generic closed loop."""

from __future__ import annotations

import importlib
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.sim.metrics import step_metrics

SCALAR_TYPES = (bool, int, float, str)

CONTROLLER_STEPS = ("auto", "compiled", "python")
"""``compiled``: the generated C step (:func:`mpc_casadi.codegen.compile_controller`, linear
Hildreth condensed controllers only; a controller that cannot be compiled runs in Python and its
rows say why); ``python``: the controller's own ``make_step``; ``auto``: compiled when the
controller supports it and the study reuses each controller for enough cases to repay the
build (:data:`COMPILE_MIN_CASES`)."""

CPU_SPLIT_NOTE = """``controller_cpu_s`` and ``plant_cpu_s`` are the case's thread CPU time
(``cpu_s``) split in proportion to the ``time.perf_counter`` time spent in the controller step
and in the plant period (read around every step; the thread clock itself is a system call that
perturbs µs intervals: timed around single steps it read 1.3–1.8× the average step)."""


def cpu_split(row: dict[str, Any]) -> None:
    """Turn the row's in-loop wall seconds into the CPU split (see :data:`CPU_SPLIT_NOTE`)."""
    wall = float(row.get("run_s") or 0.0)
    cpu = float(row.get("cpu_s") or 0.0)
    for key in ("controller", "plant"):
        w = row.pop(f"_{key}_wall_s", None)
        if w is not None:
            row[f"{key}_cpu_s"] = cpu * min(1.0, w / wall) if wall > 0 else float("nan")


COMPILE_MIN_CASES = 8
"""Under ``controller_step = "auto"`` a controller is compiled (≈ 1 s of build) only if at
least this many cases of the study share it (same controller parameters)."""


class FactorySpecError(ValidationError):
    """A factory reference cannot be resolved or the factory is not usable."""


@dataclass
class CaseSetup:
    """What a factory builds for one case.

    Parameters
    ----------
    controller
        Anything with ``make_step(y, r) -> u`` (``MPCController``, ``NMPCController``, a compiled
        runtime, your own). ``constraints`` (with ``u_min``/``u_max``/``du_min``/``du_max``) is
        used for the limit metrics when present.
    simulator
        Anything with ``measure() -> y`` and ``make_step(u) -> y``; ``output()`` (true outputs)
        is used for the metrics when present, else the measurements.
    reference
        Map from a scenario set-point row (the values after the time) to the controller's
        ``r``; default: the row as a vector.

    """

    controller: Any
    simulator: Any
    reference: Callable[[np.ndarray], np.ndarray] | None = None


@dataclass
class CaseFactory:
    """Builds the controller and plant simulator of a case from its parameters.

    Parameters
    ----------
    build
        ``build(params) -> CaseSetup`` (or a ``(controller, simulator)`` pair).
    dt
        Control period (s).
    parameters
        The parameters this factory understands and their types (``float``, ``int``, ``bool``,
        ``str``); ``None`` accepts any scalar parameter.
    defaults
        Values of parameters a study does not set.
    controller_parameters
        The parameters that change the controller (cases that share them share the
        controller, which then may be compiled once); ``None``: no reuse.
    outputs
        Output names with units, e.g. ``("position [m]", "velocity [m/s]")``.
    track
        Index of the output whose step response is scored (overshoot, settling).
    name
        Shown in tables and plots.

    """

    build: Callable[[dict[str, Any]], Any]
    dt: float
    parameters: Mapping[str, type] | None = None
    defaults: Mapping[str, Any] = field(default_factory=dict)
    controller_parameters: tuple[str, ...] | None = None
    outputs: tuple[str, ...] = ()
    track: int = 0
    name: str = "factory"

    def __post_init__(self) -> None:
        if not callable(self.build):
            raise FactorySpecError(f"factory build must be callable, got {self.build!r}")
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise FactorySpecError(f"factory dt must be a finite number > 0, got {self.dt!r}")

    # -- what the study validates against --------------------------------------------------
    def kind(self, key: str) -> type | None:
        """Declared type of ``key`` (``None``: any scalar); FactorySpecError if unknown."""
        if self.parameters is None:
            return None
        if key not in self.parameters:
            raise FactorySpecError(
                f"unknown parameter {key!r} (known: {sorted(self.parameters)})"
            )
        return self.parameters[key]

    def controller_key(self, params: Mapping[str, Any]) -> tuple[Any, ...] | None:
        """The controller-relevant parameters of a case, or ``None`` (no reuse)."""
        if self.controller_parameters is None:
            return None
        return tuple(params.get(k) for k in self.controller_parameters)

    def metric_columns(self, n_segments: int) -> dict[str, str]:
        """Metric columns (name → Arrow type name) of this factory's rows."""
        cols = dict(GENERIC_SEGMENT_METRICS)
        for i in range(1, n_segments):
            cols |= {f"seg{i}_{k}": v for k, v in GENERIC_SEGMENT_METRICS.items()}
        return cols | GENERIC_CASE_METRICS

    # -- running ---------------------------------------------------------------------------
    def setup(self, params: dict[str, Any], settings: Mapping[str, Any]) -> CaseSetup:
        """Build the case (with the controller compiled when the settings ask for it)."""
        built = self.build(dict(params))
        if isinstance(built, tuple) and len(built) == 2:
            built = CaseSetup(*built)
        if not isinstance(built, CaseSetup):
            raise FactorySpecError(
                f"{self.name}: build must return a CaseSetup or (controller, simulator), "
                f"got {type(built).__name__}"
            )
        return built

    def run(self, params: dict[str, Any], settings: Mapping[str, Any], seed: int) -> dict:
        """Run one case in closed loop and return its metrics."""
        setup = self.setup(params, settings)
        ctrl, step_kind = controller_for_step(
            setup.controller, settings.get("controller_step", "python"),
            self.controller_key(params), settings.get("compile_keys", ()),
        )
        return closed_loop_metrics(
            ctrl, setup.simulator, setup.reference, settings, self.dt, self.track
        ) | {"controller_step": step_kind}


GENERIC_SEGMENT_METRICS: dict[str, str] = {
    "overshoot_pct": "float64",
    "settling_s": "float64",
    "final_y": "float64",
    "iae": "float64",
    "stable": "bool",
}
"""Per set-point segment, for the tracked output: overshoot (% of the step), settling to ±10 %
(s), final value, integral of the absolute tracking error, stable; later segments ``seg<k>_``."""

GENERIC_CASE_METRICS: dict[str, str] = {
    "at_limit_pct": "float64",
    "limit_violations": "int64",
    "non_solved_steps": "int64",
    "max_abs_y": "float64",
    "controller_step": "string",
    "controller_cpu_s": "float64",
    "plant_cpu_s": "float64",
    "median_step_us": "float64",
    "p99_step_us": "float64",
    "max_step_us": "float64",
    "run_s": "float64",
    "cpu_s": "float64",
    "worker": "string",
}
"""Limit activity (when the controller exposes ``constraints``), non-solved steps (when it keeps
a ``log``), which step ran, controller and plant CPU, and timing of one case."""


_COMPILED: dict[Any, Any] = {}


def controller_for_step(
    ctrl: Any, mode: str, key: Any, compile_keys: Any
) -> tuple[Any, str]:
    """The controller to step and how (``"compiled"``, ``"python"`` or ``"python (why)"``).

    ``compile_keys``: the controller keys the planner found shared by enough cases (auto).
    Compiled runtimes are cached per worker by ``key`` and reset before reuse.
    """
    if mode == "python" or (mode == "auto" and (key is None or key not in compile_keys)):
        return ctrl, "python"
    from mpc_casadi.linear.controller import MPCController

    if not isinstance(ctrl, MPCController):
        return ctrl, f"python ({type(ctrl).__name__} has no compiled step)"
    cache_key = (key, id(type(ctrl))) if key is not None else None
    runtime = _COMPILED.get(cache_key) if cache_key is not None else None
    if runtime is None:
        from mpc_casadi.codegen import compile_controller
        from mpc_casadi.core.errors import CodegenError

        try:
            runtime = compile_controller(ctrl)
        except CodegenError as exc:
            return ctrl, f"python (not compilable: {' '.join(str(exc).split())[:120]})"
        if cache_key is not None:
            if len(_COMPILED) >= 16:
                _COMPILED.clear()
            _COMPILED[cache_key] = runtime
    else:
        runtime.reset()
    return runtime, "compiled"


def _reference_rows(settings: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    rows = [list(v) for v in settings.get("setpoints", [])]
    if not rows:
        raise ValidationError("the scenario of a factory study needs [[t, r_1, ...]] set-points")
    return np.array([r[0] for r in rows]), np.array([r[1:] for r in rows], dtype=float)


def closed_loop_metrics(
    ctrl: Any,
    sim: Any,
    reference: Callable[[np.ndarray], np.ndarray] | None,
    settings: Mapping[str, Any],
    dt: float,
    track: int = 0,
) -> dict[str, Any]:
    """Run ``ctrl`` against ``sim`` over the scenario and score the tracked output."""
    times, rows = _reference_rows(settings)
    refs = [np.asarray(reference(r) if reference else r, dtype=float) for r in rows]
    steps = round(float(settings["duration"]) / dt)
    t_grid = np.arange(steps) * dt
    idx = np.searchsorted(times, t_grid + 1e-9, side="right") - 1
    y = np.asarray(sim.measure(), dtype=float)
    ny = y.shape[0]
    has_output = callable(getattr(sim, "output", None))
    y_true = np.empty((steps, ny))
    u_first = np.asarray(getattr(ctrl, "u", None) if hasattr(ctrl, "u") else [], dtype=float)
    u_log: list[np.ndarray] = []
    step_t = np.empty(steps)
    n_bad = 0
    ctrl_wall = plant_wall = 0.0
    log = getattr(ctrl, "log", None)
    clock = time.perf_counter
    for k in range(steps):
        r = refs[idx[k]]
        t0 = clock()
        u = np.asarray(ctrl.make_step(y, r), dtype=float).reshape(-1)
        t1 = clock()
        step_t[k] = t1 - t0
        ctrl_wall += t1 - t0
        if log:
            n_bad += getattr(log[-1].status, "value", "solved") != "solved"
        y_true[k] = sim.output() if has_output else y
        u_log.append(u)
        t2 = clock()
        y = np.asarray(sim.make_step(u), dtype=float)
        plant_wall += clock() - t2
    U = np.array(u_log)
    out: dict[str, Any] = {}
    start = float(y_true[0, track])
    for i in range(len(refs)):
        sel = idx == i
        prefix = "" if i == 0 else f"seg{i}_"
        target = float(rows[i][track])
        yt = y_true[sel, track]
        res = {
            f"{prefix}final_y": float(yt[-1]) if yt.size else math.nan,
            f"{prefix}iae": float(np.sum(np.abs(yt - target)) * dt),
            f"{prefix}overshoot_pct": math.nan,
            f"{prefix}settling_s": math.nan,
            f"{prefix}stable": bool(np.all(np.isfinite(yt))),
        }
        if yt.size >= 2 and target != start:
            m = step_metrics(t_grid[sel], yt, start, target)
            res |= {
                f"{prefix}overshoot_pct": m.overshoot_pct,
                f"{prefix}settling_s": m.settling_time,
                f"{prefix}stable": m.stable,
            }
        out |= res
        start = target
    c = getattr(ctrl, "constraints", None)
    at_limit, viol = math.nan, 0
    if c is not None and hasattr(c, "u_min") and U.size:
        du = np.diff(np.vstack([u_first.reshape(1, -1) if u_first.size else U[:1], U]), axis=0)
        tol = 1e-9
        at = (U <= c.u_min + tol) | (U >= c.u_max - tol)
        at |= (du >= c.du_max - tol) | (du <= c.du_min + tol)
        at_limit = 100.0 * float(np.mean(np.any(at, axis=1)))
        bad = (U < c.u_min - tol) | (U > c.u_max + tol)
        viol = int(np.count_nonzero(np.any(bad, axis=1)))
    return out | {
        "at_limit_pct": at_limit,
        "limit_violations": viol,
        "non_solved_steps": n_bad,
        "max_abs_y": float(np.max(np.abs(y_true[:, track]))),
        "_controller_wall_s": ctrl_wall,
        "_plant_wall_s": plant_wall,
        "median_step_us": 1e6 * float(np.median(step_t)),
        "p99_step_us": 1e6 * float(np.percentile(step_t, 99)),
        "max_step_us": 1e6 * float(np.max(step_t)),
    }


def _as_factory(obj: Any, where: str) -> Any:
    """A factory object from what a reference names (a factory, a class, or a function)."""
    if isinstance(obj, type):
        obj = obj()
    if hasattr(obj, "run") and hasattr(obj, "dt") and hasattr(obj, "metric_columns"):
        return obj
    if callable(obj):
        dt = getattr(obj, "dt", None)
        if dt is None:
            raise FactorySpecError(
                f"{where}: a factory function needs a control period: give it a 'dt' "
                "attribute or return a CaseFactory"
            )
        return CaseFactory(
            build=obj,
            dt=dt,
            parameters=getattr(obj, "parameters", None),
            defaults=getattr(obj, "defaults", {}),
            controller_parameters=getattr(obj, "controller_parameters", None),
            outputs=tuple(getattr(obj, "outputs", ())),
            track=int(getattr(obj, "track", 0)),
            name=getattr(obj, "__name__", "factory"),
        )
    raise FactorySpecError(f"{where}: {obj!r} is not a factory")


@lru_cache(maxsize=32)
def _resolve_name(ref: str) -> Any:
    module, sep, attr = ref.partition(":")
    if not sep or not module or not attr:
        raise FactorySpecError(f"study.factory must be 'module:function', got {ref!r}")
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise FactorySpecError(f"study.factory: cannot import {module!r}: {exc}") from None
    obj = mod
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise FactorySpecError(f"study.factory: {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return _as_factory(obj, f"study.factory {ref!r}")


def resolve_factory(ref: Any) -> Any:
    """The factory a study names: ``"module:function"`` or an object (factory or function).

    (The Delphin2 presets, ``factory = "delphin2"`` or none, are resolved by the study itself.)
    """
    if isinstance(ref, str):
        return _resolve_name(ref)
    return _as_factory(ref, "study.factory")
