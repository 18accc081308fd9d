"""The fault battery: bad measurements and set-points fed to a Delphin2 controller on the tank."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mpc_casadi.core.errors import MpcCasadiError
from mpc_casadi.core.validation import one_of
from mpc_casadi.delphin2.presets import ONBOARD_FALLBACK, ONBOARD_LIMITS, tank_simulator

DEPTH, PITCH = 0, 1
RECOVERY_STEPS = 50
"""An episode has recovered when its last 50 steps were answered by the solver …"""
RECOVERY_BAND = 0.15
"""… with the true depth within 0.15 m of its demand on each of them."""
FAULTY_READING = (0.15, 0.2)
"""A reading counts as faulty (implausible) when it is NaN or off the truth by more than this
(depth m, pitch rad); a faulty set-point is one that differs from the nominal demand."""
CONTROLLER_KINDS = ("linear", "nmpc")
ONBOARD_SKIP_STUCK = replace(ONBOARD_FALLBACK, on_stuck_sensor="skip")
"""The battery's onboard settings: :data:`~mpc_casadi.delphin2.presets.ONBOARD_FALLBACK` with a
stuck sensor's readings skipped (not generated in C yet, so not in the preset itself)."""
SETTINGS_KINDS = ("default", "onboard")


@dataclass(frozen=True)
class Fault:
    """One fault: from ``start`` [s] for ``duration`` [s] the reading or set-point is corrupted.

    ``kind``: ``"value"`` (output ``channel`` reads ``value``), ``"offset"`` (reads the truth
    plus ``value``), ``"nan"`` (every output reads NaN), ``"stuck"`` (output ``channel`` keeps
    the reading it had at ``start``) or ``"setpoint"`` (the demand of output ``channel`` is
    ``value``). ``setpoint`` is the nominal depth demand of the episode [m].
    """

    name: str
    kind: str
    value: float = 0.0
    channel: int = DEPTH
    start: float = 10.0
    duration: float = 3.0
    setpoint: float = 1.0

    def __post_init__(self) -> None:
        one_of(self.kind, "kind", ("value", "offset", "nan", "stuck", "setpoint"))

    def active(self, t: float) -> bool:
        """True while the fault is on."""
        return self.start - 1e-9 <= t < self.start + self.duration - 1e-9


FAULTS: tuple[Fault, ...] = (
    Fault("depth 1e6 m ×30", "value", 1e6),
    Fault("depth 1e300 m ×30", "value", 1e300),
    Fault("depth +10 m ×30", "offset", 10.0),
    Fault("depth +50 m ×30", "offset", 50.0),
    Fault("NaN burst ×30", "nan"),
    Fault("pitch 100 rad ×15", "value", 100.0, channel=PITCH, duration=1.5),
    Fault("depth stuck ×100", "stuck", start=3.0, duration=10.0, setpoint=2.0),
    Fault("set-point 1e6 ×30", "setpoint", 1e6),
    Fault("set-point 1e10 ×30", "setpoint", 1e10),
)
"""The battery's faults (the reliability issue's probe: absurd words, 10–50 m jumps, 1e300, NaN
bursts, a 1.5 s burst of 100 rad pitch, a frozen depth reading while the vehicle descends to 2 m,
implausible set-points)."""
SHORT_FAULTS = tuple(FAULTS[i] for i in (1, 2, 5, 6, 8))
"""The short form run by default in the tests."""


@dataclass
class EpisodeResult:
    """What one episode measured."""

    fault: str
    controller: str
    settings: str
    recovered: bool
    final_error: float
    max_tail_error: float
    tail_solver_steps: int
    faulty_used: int
    faulty_offered: int
    input_violations: int
    untyped_errors: int
    typed_errors: int
    stuck_flags: int
    cpu_time: float

    def row(self) -> dict[str, Any]:
        """The result as a table row."""
        return dict(self.__dict__)


def build_controller(kind: str, settings: str) -> Any:
    """A Delphin2 controller (``"linear"`` or ``"nmpc"``), default or onboard fallback.

    ``settings="onboard"`` uses :data:`ONBOARD_SKIP_STUCK`; the NMPC is
    :data:`~mpc_casadi.delphin2.nmpc_study.NMPC_FIG2` (RTI, Np = 50).
    """
    one_of(kind, "controller", CONTROLLER_KINDS)
    one_of(settings, "settings", SETTINGS_KINDS)
    from mpc_casadi.shell.fallback import FallbackSettings

    fb = ONBOARD_SKIP_STUCK if settings == "onboard" else FallbackSettings()
    if kind == "linear":
        from mpc_casadi.delphin2.presets import delphin2_controller

        return delphin2_controller(fallback=fb)
    from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc

    return delphin2_nmpc(NMPC_FIG2, fallback=fb)


def run_episode(
    fault: Fault,
    controller: Any,
    *,
    duration: float = 45.0,
    seed: int = 0,
    labels: tuple[str, str] = ("", ""),
) -> EpisodeResult:
    """Run one episode on the tank simulator and measure it (see the module constants)."""
    sim = tank_simulator(seed=seed)
    dt = sim.dt
    steps = round(duration / dt)
    lim = ONBOARD_LIMITS
    u = np.asarray(controller.u, dtype=float)
    nominal = np.array([fault.setpoint, 0.0])
    stuck_value: float | None = None
    depth_err = np.zeros(steps)
    sources: list[str] = []
    faulty_used = faulty_offered = violations = untyped = typed = stuck = 0
    tol = np.asarray(FAULTY_READING)
    t0 = time.process_time()
    for k in range(steps):
        t = k * dt
        y_true = sim.output()
        y = sim.measure()
        r = nominal.copy()
        on = fault.active(t)
        if fault.kind == "stuck":
            if on:
                stuck_value = y[fault.channel] if stuck_value is None else stuck_value
                y[fault.channel] = stuck_value
        elif on and fault.kind == "value":
            y[fault.channel] = fault.value
        elif on and fault.kind == "offset":
            y[fault.channel] += fault.value
        elif on and fault.kind == "nan":
            y[:] = np.nan
        elif on and fault.kind == "setpoint":
            r[fault.channel] = fault.value
        bad_reading = bool(np.any(~(np.abs(y - y_true) <= tol)))
        bad_setpoint = bool(np.any(r != nominal))
        try:
            u_new = np.asarray(controller.make_step(y, r), dtype=float)
        except MpcCasadiError:
            typed += 1
            u_new = u
        except Exception:  # counted: the battery's goal is none
            untyped += 1
            u_new = u
        rec = controller.log[-1] if getattr(controller, "log", None) else None
        if bad_reading or bad_setpoint:
            faulty_offered += 1
            if rec is not None and (
                (bad_reading and rec.measurement_ok) or (bad_setpoint and rec.setpoint_ok)
            ):
                faulty_used += 1
        if rec is not None:
            sources.append(rec.source)
            stuck += bool(getattr(rec, "stuck_sensor", False))
        du = u_new - u
        if np.any(u_new < lim.u_min - 1e-9) or np.any(u_new > lim.u_max + 1e-9) or np.any(
            du < lim.du_min - 1e-9
        ) or np.any(du > lim.du_max + 1e-9):
            violations += 1
        u = u_new
        sim.advance(u)
        depth_err[k] = abs(sim.output()[DEPTH] - nominal[DEPTH])
    cpu = time.process_time() - t0
    tail = depth_err[-RECOVERY_STEPS:]
    tail_solver = sum(s == "qp" for s in sources[-RECOVERY_STEPS:])
    recovered = bool(tail_solver == RECOVERY_STEPS and np.all(tail < RECOVERY_BAND))
    return EpisodeResult(
        fault.name, labels[0], labels[1], recovered, float(depth_err[-1]), float(tail.max()),
        int(tail_solver), faulty_used, faulty_offered, violations, untyped, typed, stuck, cpu,
    )


def run_battery(
    faults: Sequence[Fault] = FAULTS,
    controllers: Sequence[str] = CONTROLLER_KINDS,
    settings: Sequence[str] = SETTINGS_KINDS,
    *,
    duration: float = 45.0,
    progress: Callable[[EpisodeResult], None] | None = None,
) -> list[EpisodeResult]:
    """Every fault × controller × settings episode (one controller per pair, reset between)."""
    results = []
    for kind in controllers:
        for setting in settings:
            ctrl = build_controller(kind, setting)
            for fault in faults:
                ctrl.reset()
                res = run_episode(fault, ctrl, duration=duration, labels=(kind, setting))
                results.append(res)
                if progress is not None:
                    progress(res)
    return results


def format_table(results: Sequence[EpisodeResult]) -> str:
    """A Markdown table of the battery."""
    head = ("fault", "controller", "settings", "recovered", "max |e| last 50 [m]",
            "solver steps last 50", "faulty used / offered", "limit viol.", "untyped",
            "stuck flags")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        lines.append(
            f"| {r.fault} | {r.controller} | {r.settings} | {'yes' if r.recovered else 'NO'} | "
            f"{r.max_tail_error:.3f} | {r.tail_solver_steps} | {r.faulty_used} / "
            f"{r.faulty_offered} | {r.input_violations} | {r.untyped_errors} | {r.stuck_flags} |"
        )
    return "\n".join(lines)


__all__ = [
    "FAULTS", "SHORT_FAULTS", "EpisodeResult", "Fault", "build_controller", "format_table",
    "run_battery", "run_episode",
]
