"""Closed-loop runs: controller and simulator stepped together, everything recorded."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import positive_int
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.sim.simulator import Simulator

SetPoint = Callable[[float], Any] | Sequence[float] | np.ndarray


@dataclass
class ClosedLoopResult:
    """Time series of one closed-loop run (row k is sample k; ``t[k] = k·dt``)."""

    t: np.ndarray
    y_true: np.ndarray
    y_meas: np.ndarray
    r: np.ndarray
    u: np.ndarray
    du: np.ndarray
    du_solver: np.ndarray
    x_plant: np.ndarray
    iterations: np.ndarray
    statuses: list[str]
    sources: list[str]
    step_time: np.ndarray
    solve_time: np.ndarray
    limits: dict[str, np.ndarray] = field(default_factory=dict)

    def limit_violations(self, tol: float = 1e-9) -> int:
        """Number of samples at which an applied input left its amplitude or rate limits."""
        lim = self.limits
        bad = (self.u < lim["u_min"] - tol) | (self.u > lim["u_max"] + tol)
        bad |= (self.du < lim["du_min"] - tol) | (self.du > lim["du_max"] + tol)
        return int(np.count_nonzero(np.any(bad, axis=1)))


#: Relative tolerance of the controller/simulator period check.
PERIOD_RTOL = 1e-9


def controller_period(controller: Any) -> float | None:
    """The control period a controller was built for, or None when it exposes none.

    Looked up as ``controller.plant.dt`` (:class:`MPCController`), ``controller.settings.dt``
    (:class:`NMPCController`), ``controller.dt``, then on ``controller.controller`` (the Python
    controller behind a compiled runtime).
    """
    for path in (("plant", "dt"), ("settings", "dt"), ("dt",)):
        obj = controller
        for attr in path:
            obj = getattr(obj, attr, None)
            if obj is None:
                break
        if obj is None or isinstance(obj, bool):
            continue
        try:
            value = float(obj)
        except Exception:  # not a number: not a period
            continue
        if np.isfinite(value) and value > 0:
            return value
    inner = getattr(controller, "controller", None)
    if inner is not None and inner is not controller:
        return controller_period(inner)
    return None


def run_closed_loop(
    controller: MPCController,
    simulator: Simulator,
    setpoint: SetPoint,
    steps: int,
    *,
    events: Sequence[tuple[float, Callable[[Simulator], None]]] = (),
    measurement_filter: Callable[[int, np.ndarray], np.ndarray] | None = None,
) -> ClosedLoopResult:
    """Run ``steps`` control periods from the simulator's current state.

    A controller whose period (:func:`controller_period`) differs from ``simulator.dt`` is
    refused with a :class:`ValidationError`. At sample k the simulator's measurement is passed
    (optionally through ``measurement_filter(k, y)``, e.g. to inject dropouts or spikes) to the
    controller with the
    set-point ``r(t_k)`` (a vector, or a reference preview of shape (Np, ny) whose first row is
    recorded in ``r``); the returned input is applied for one period. ``events`` are
    ``(time, action)`` pairs; the action is called once on the simulator when that time is
    reached (e.g. ``sim.replace_model(...)``).
    """
    steps = positive_int(steps, "steps")
    dt = simulator.dt
    period = controller_period(controller)
    if period is not None and abs(period - dt) > PERIOD_RTOL * max(period, dt):
        raise ValidationError(
            f"the controller's period is {period:g} s but the simulator's dt is {dt:g} s: each "
            "make_step would be applied for the wrong time; build the controller (or the "
            f"simulator) with the same period"
        )
    ny, nu = simulator.model.ny, simulator.model.nu
    if callable(setpoint):
        r_fn = setpoint
    else:
        r_const = np.asarray(setpoint, dtype=float)

        def r_fn(_t: float) -> np.ndarray:
            return r_const

    pending = sorted(events, key=lambda e: e[0])
    out = {
        k: []
        for k in (
            "y_true",
            "y_meas",
            "r",
            "u",
            "du",
            "dus",
            "x",
            "it",
            "st",
            "src",
            "tstep",
            "tsolve",
        )
    }
    y = simulator.measure()
    for k in range(steps):
        t = k * dt
        while pending and pending[0][0] <= t + 1e-12:
            pending.pop(0)[1](simulator)
        y_used = measurement_filter(k, y) if measurement_filter is not None else y
        r_given = np.asarray(r_fn(t), dtype=float)
        # a preview (Np, ny) goes to the controller as it is; its first row is recorded
        r = r_given[0] if r_given.ndim == 2 else r_given.reshape(-1)
        u_prev = controller.u
        u = controller.make_step(y_used, r_given if r_given.ndim == 2 else r)
        rec = controller.log[-1] if controller.record else None
        out["y_true"].append(simulator.model.output(simulator.x))
        out["y_meas"].append(np.asarray(y_used, dtype=float))
        out["x"].append(simulator.x.copy())
        out["r"].append(r)
        out["u"].append(u)
        out["du"].append(u - u_prev)
        out["dus"].append(rec.du_solver if rec else np.full(nu, np.nan))
        out["it"].append(rec.iterations if rec else 0)
        out["st"].append(rec.status.value if rec else "")
        out["src"].append(rec.source if rec else "")
        out["tstep"].append(rec.step_time if rec else np.nan)
        out["tsolve"].append(rec.solve_time if rec else np.nan)
        y = simulator.make_step(u)
    c = controller.constraints
    nu_lim = {"u_min": c.u_min, "u_max": c.u_max, "du_min": c.du_min, "du_max": c.du_max}
    del ny
    return ClosedLoopResult(
        t=np.arange(steps) * dt,
        y_true=np.array(out["y_true"]),
        y_meas=np.array(out["y_meas"]),
        r=np.array(out["r"]),
        u=np.array(out["u"]),
        du=np.array(out["du"]),
        du_solver=np.array(out["dus"]),
        x_plant=np.array(out["x"]),
        iterations=np.array(out["it"]),
        statuses=out["st"],
        sources=out["src"],
        step_time=np.array(out["tstep"]),
        solve_time=np.array(out["tsolve"]),
        limits=nu_lim,
    )
