"""Closed-loop runs: controller and simulator stepped together, everything recorded."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.figures import (
    SETPOINT_STYLE,
    axis_label,
    draw_limits,
    names_or_default,
    pyplot,
)
from mpc_casadi.core.validation import positive_int
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.sim.simulator import Simulator

SetPoint = Callable[[float], Any] | Sequence[float] | np.ndarray


@dataclass
class ClosedLoopResult:
    """Time series of one closed-loop run (row k is sample k; ``t[k] = k·dt``).

    Look at it with ``print(result)`` (a few summary lines), :meth:`plot` (outputs with
    set-points, inputs and their changes with the hard limits, solver iterations) and
    :meth:`to_frame` (one row per step). The signal names and units come from the simulated
    model when it has them (``output_names``/``output_units`` … of a :class:`~mpc_casadi.Model`).
    """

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
    output_names: tuple[str, ...] = ()
    output_units: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()

    def limit_violations(self, tol: float = 1e-9) -> int:
        """Number of samples at which an applied input left its amplitude or rate limits."""
        lim = self.limits
        bad = (self.u < lim["u_min"] - tol) | (self.u > lim["u_max"] + tol)
        bad |= (self.du < lim["du_min"] - tol) | (self.du > lim["du_max"] + tol)
        return int(np.count_nonzero(np.any(bad, axis=1)))

    @property
    def dt(self) -> float:
        """Control period [s] (NaN for a run of one step)."""
        return float(self.t[1] - self.t[0]) if self.t.size > 1 else float("nan")

    def _names(self) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
        ny, nu, nx = self.y_true.shape[1], self.u.shape[1], self.x_plant.shape[1]
        return (
            names_or_default(self.output_names, ny, "y"),
            names_or_default(self.input_names, nu, "u"),
            names_or_default(self.state_names, nx, "x"),
        )

    def _units(self, units: tuple[str, ...], n: int) -> tuple[str, ...]:
        return tuple(units) if len(units) == n else ("",) * n

    def __repr__(self) -> str:
        steps = len(self.t)
        if steps == 0:
            return "ClosedLoopResult(0 steps)"
        y_names, u_names, _ = self._names()
        y_units = self._units(self.output_units, len(y_names))
        u_units = self._units(self.input_units, len(u_names))

        def values(vec: np.ndarray, names: tuple[str, ...], units: tuple[str, ...]) -> str:
            return ", ".join(
                f"{n} {v:.4g}{' ' + un if un and un != '-' else ''}"
                for n, v, un in zip(names, vec, units, strict=True)
            )

        sources = dict(Counter(self.sources))
        statuses = dict(Counter(self.statuses))
        step = self.step_time[np.isfinite(self.step_time)]
        step_txt = f"{1e6 * float(np.median(step)):.0f} µs" if step.size else "n/a"
        violations = self.limit_violations() if self.limits else "n/a (no limits recorded)"
        return "\n".join(
            [
                f"ClosedLoopResult: {steps} steps of {self.dt:g} s "
                f"({steps * self.dt if steps > 1 else 0:g} s), "
                f"{_count(len(y_names), 'output')}, {_count(len(u_names), 'input')}",
                f"  final output   {values(self.y_true[-1], y_names, y_units)}",
                f"  final set-point {values(self.r[-1], y_names, y_units)}",
                f"  final input    {values(self.u[-1], u_names, u_units)}",
                f"  limit violations {violations}, sources {sources}",
                f"  statuses {statuses}, max iterations {int(np.max(self.iterations))}, "
                f"median step {step_txt}",
            ]
        )

    def to_frame(self) -> Any:
        """One row per control step, as a pandas DataFrame.

        Columns (``<y>``, ``<u>``, ``<x>`` are the output, input and state names, or their
        indices ``y0``, ``u0``, ``x0`` … when the model has none):

        - ``t``: time of the sample [s];
        - ``y_true_<y>``: true plant output; ``y_meas_<y>``: the measurement given to the
          controller (noise, offsets, dropouts as NaN); ``r_<y>``: set-point;
        - ``u_<u>``: applied input (clamped to the hard limits); ``du_<u>``: its change from the
          previous step; ``du_solver_<u>``: the change the solver proposed (NaN when the step did
          not solve a QP);
        - ``x_<x>``: plant state at the sample;
        - ``iterations``: solver iterations; ``status``: :class:`~mpc_casadi.SolverStatus` value;
          ``source``: where the input came from (``"qp"``, ``"shifted_plan"``, ``"hold"``);
        - ``step_time_s``, ``solve_time_s``: wall time of the controller step and of its solve.
        """
        import pandas as pd

        y_names, u_names, x_names = self._names()
        cols: dict[str, Any] = {"t": self.t}
        for key, arr, names in (
            ("y_true", self.y_true, y_names),
            ("y_meas", self.y_meas, y_names),
            ("r", self.r, y_names),
            ("u", self.u, u_names),
            ("du", self.du, u_names),
            ("du_solver", self.du_solver, u_names),
            ("x", self.x_plant, x_names),
        ):
            for j, name in enumerate(names):
                cols[f"{key}_{name}"] = arr[:, j]
        cols["iterations"] = self.iterations
        cols["status"] = list(self.statuses)
        cols["source"] = list(self.sources)
        cols["step_time_s"] = self.step_time
        cols["solve_time_s"] = self.solve_time
        return pd.DataFrame(cols)

    def plot(
        self,
        *,
        title: str = "",
        output_scale: Sequence[float] | None = None,
        output_units: Sequence[str] | None = None,
    ) -> Any:
        """Outputs, inputs, input changes and solver iterations against time; returns the Figure.

        One panel per output (true and measured output, set-point dashed), one for the inputs
        and one for their changes per step with the hard limits (red dash-dot, in the legend),
        one for the iterations. Axis labels carry the model's units when it has them.
        ``output_scale`` multiplies each output for display, ``output_units`` names the displayed
        units (e.g. ``output_scale=(1, 180/π), output_units=("m", "deg")``; a scaled output
        without a new unit is labelled ``×scale``). Works headless (Agg).
        """
        return closed_loop_figure(
            self, title=title, output_scale=output_scale, output_units=output_units
        )


def closed_loop_figure(
    result: ClosedLoopResult,
    *,
    title: str = "",
    output_scale: Sequence[float] | None = None,
    output_units: Sequence[str] | None = None,
) -> Any:
    """The figure of :meth:`ClosedLoopResult.plot`."""
    plt = pyplot()
    y_names, u_names, _ = result._names()
    ny, nu = len(y_names), len(u_names)
    relabel = output_units is not None
    y_units = tuple(output_units) if relabel else result._units(result.output_units, ny)
    u_units = result._units(result.input_units, nu)
    scale = list(output_scale) if output_scale is not None else [1.0] * ny
    fig, axes = plt.subplots(ny + 3, 1, figsize=(8, 1.9 * (ny + 3)), sharex=True)
    t = result.t
    for i in range(ny):
        ax, s = axes[i], float(scale[i]) if i < len(scale) else 1.0
        ax.plot(t, result.y_meas[:, i] * s, color="0.7", lw=0.8, label="measured")
        ax.plot(t, result.y_true[:, i] * s, lw=1.5, label="true")
        ax.plot(t, result.r[:, i] * s, label="set-point", **SETPOINT_STYLE)
        label = axis_label(y_names[i], y_units[i])
        ax.set_ylabel(label if s == 1.0 or relabel else f"{label} ×{s:.4g}")
        ax.legend(loc="best", fontsize=7)
        ax.grid(alpha=0.3)
    one_unit = u_units[0] if len(set(u_units)) == 1 else ""
    lim = result.limits
    ax = axes[ny]
    for j in range(nu):
        ax.step(t, result.u[:, j], where="post", label=axis_label(u_names[j], u_units[j]))
    if lim:
        draw_limits(ax, lim["u_min"], lim["u_max"], result.u, "input limits (min, max)")
    ax.set_ylabel(axis_label("input", one_unit))
    ax.legend(loc="best", fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax = axes[ny + 1]
    for j in range(nu):
        ax.step(t, result.du[:, j], where="post", label=f"Δ{u_names[j]}")
    if lim:
        draw_limits(ax, lim["du_min"], lim["du_max"], result.du, "rate limits (min, max)")
    ax.set_ylabel(axis_label("Δinput per step", one_unit))
    ax.legend(loc="best", fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax = axes[ny + 2]
    ax.step(t, result.iterations, where="post", label="iterations per step")
    ax.set_ylabel("solver iterations [-]")
    ax.legend(loc="best", fontsize=7)
    ax.set_xlabel("time [s]")
    ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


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
        **_signal_names(simulator.model),
    )


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _signal_names(model: Any) -> dict[str, tuple[str, ...]]:
    """The names and units a simulated model declares (empty when it has none)."""
    keys = ("output_names", "output_units", "input_names", "input_units", "state_names")
    return {k: tuple(getattr(model, k, ()) or ()) for k in keys}
