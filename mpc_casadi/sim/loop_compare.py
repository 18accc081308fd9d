"""Closed-loop cross-validation: one MPC scenario, every backend, identical QPs and trajectories."""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.figures import LIMIT_STYLE, SETPOINT_STYLE, axis_label, pyplot
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.qp.crossval import BackendSpec, column_legend, jsonable, pick_reference
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.sim.closed_loop import ClosedLoopResult, run_closed_loop
from mpc_casadi.sim.simulator import Simulator


@dataclass(frozen=True)
class Scenario:
    """A closed-loop experiment that can be repeated with any backend.

    ``make_controller(spec)`` builds the controller for a :class:`BackendSpec`;
    ``make_simulator()`` a fresh plant; ``setpoint`` and ``events`` are passed to
    :func:`run_closed_loop`.
    """

    name: str
    make_controller: Callable[[BackendSpec], MPCController]
    make_simulator: Callable[[], Simulator]
    setpoint: Any
    steps: int
    events: tuple[tuple[float, Callable[[Simulator], None]], ...] = ()


@dataclass
class LoopCompareRow:
    """One backend on one scenario.

    Replay columns score the backend on the reference run's QPs (identical problems, solved in
    sequence with updates and warm starts as in the controller); closed-loop columns compare its
    own run with the reference run.
    """

    backend: str
    replay_agree: int
    replay_steps: int
    replay_max_x_error: float
    replay_median_x_error: float
    replay_worst_violation: float
    replay_max_objective_gap: float
    replay_statuses: dict[str, int]
    median_iterations: float
    max_iterations: int
    solve_median_us: float
    solve_p95_us: float
    solve_max_us: float
    loop_max_du_diff: float
    loop_max_y_diff: float
    loop_limit_violations: int
    loop_fallback_steps: int
    loop_statuses: dict[str, int]
    step_median_us: float
    step_p95_us: float
    step_max_us: float
    error: str = ""


COMPARE_COLUMNS: dict[str, str] = {
    "backend": "backend label (registry name; hildreth[paper] is Hildreth with the paper's "
    "settings)",
    "agree": "replayed QPs whose solution agrees with the reference backend's, "
    "‖x−x_ref‖∞ / (1+‖x_ref‖∞) ≤ agree_tol (default 1e-5), out of the QPs replayed",
    "max xerr": "largest of that scaled solution error over the replay",
    "worst viol": "largest constraint violation (primal residual, recomputed by the toolkit) "
    "of any replayed answer",
    "obj gap": "largest objective gap |f − f_ref| / (1 + |f_ref|) over the replay",
    "it med": "median solver iterations per replayed QP",
    "solve med/p95/max us": "wall time of one replayed solve [µs]: median, 95th percentile, "
    "maximum",
    "max Δu": "largest |u − u_ref| between this backend's own closed-loop run and the "
    "reference run (applied inputs)",
    "max Δy": "largest |y − y_ref| between the two runs (true plant outputs)",
    "viol": "closed-loop samples whose applied input left its amplitude or rate limits "
    "(0 expected: inputs are clamped)",
    "fallbk": "closed-loop steps whose input did not come from an accepted QP answer "
    "(previous plan shifted, or input held)",
}
"""What each column of :meth:`LoopCompareResult.table` (``mpc-casadi compare``) means."""


def compare_legend() -> str:
    """The column legend of the ``compare`` table (:data:`COMPARE_COLUMNS`), wrapped."""
    return column_legend(COMPARE_COLUMNS)


@dataclass
class LoopCompareResult:
    """Rows per backend, the reference used, and the closed-loop runs (for plots).

    Look at it with ``print(result)`` (reference, agreement and fallbacks in a few lines),
    :meth:`table` (the ``compare`` table; :data:`COMPARE_COLUMNS` explains each column),
    :meth:`plot` and :meth:`to_frame` (one row per backend).
    """

    scenario: str
    reference: str
    rows: list[LoopCompareRow]
    runs: dict[str, ClosedLoopResult] = field(default_factory=dict)
    replay_times: dict[str, np.ndarray] = field(default_factory=dict)
    agree_tol: float = 1e-5

    def table(self) -> str:
        """Fixed-width text table of the main columns."""
        head = (
            f"{'backend':22}{'agree':>9}{'max xerr':>10}{'worst viol':>11}{'obj gap':>9}"
            f"{'it med':>7}{'solve med/p95/max us':>23}{'max Δu':>9}{'max Δy':>9}"
            f"{'viol':>5}{'fallbk':>7}"
        )
        lines = [f"scenario: {self.scenario}   reference: {self.reference}", head, "-" * len(head)]
        for r in self.rows:
            if r.error:
                lines.append(f"{r.backend:22}  failed: {r.error}")
                continue
            times = f"{r.solve_median_us:.0f}/{r.solve_p95_us:.0f}/{r.solve_max_us:.0f}"
            lines.append(
                f"{r.backend:22}{r.replay_agree:>5}/{r.replay_steps:<3}{r.replay_max_x_error:>10.1e}"
                f"{r.replay_worst_violation:>11.1e}{r.replay_max_objective_gap:>9.1e}"
                f"{r.median_iterations:>7.0f}{times:>23}{r.loop_max_du_diff:>9.1e}"
                f"{r.loop_max_y_diff:>9.1e}{r.loop_limit_violations:>5}{r.loop_fallback_steps:>7}"
            )
        return "\n".join(lines)

    def __repr__(self) -> str:
        ok = [r for r in self.rows if not r.error]
        failed = [r.backend for r in self.rows if r.error]
        lines = [
            f"LoopCompareResult: scenario {self.scenario!r}, reference {self.reference}, "
            f"{len(self.rows)} backends (agree_tol {self.agree_tol:g})"
        ]
        if ok:
            agree_all = [r.backend for r in ok if r.replay_agree == r.replay_steps]
            lines.append(f"  agree on every replayed QP: {len(agree_all)}/{len(ok)}")
            worst = max(ok, key=lambda r: r.replay_max_x_error)
            lines.append(f"  largest x error: {worst.backend} {worst.replay_max_x_error:.1e}")
            fast = min(ok, key=lambda r: r.solve_median_us)
            lines.append(f"  fastest median solve: {fast.backend} {fast.solve_median_us:.0f} µs")
            lines.append(
                "  closed-loop limit violations "
                f"{sum(r.loop_limit_violations for r in ok)}, fallback steps "
                f"{sum(r.loop_fallback_steps for r in ok)}"
            )
        if failed:
            lines.append(f"  failed: {', '.join(failed)}")
        return "\n".join(lines)

    def to_frame(self) -> Any:
        """One row per backend, as a pandas DataFrame (the fields of :class:`LoopCompareRow`).

        Columns (the ``compare`` table header in brackets, see :data:`COMPARE_COLUMNS`):

        - ``backend`` [backend]; ``error``: the exception of a backend that failed ("" if none);
        - replay of the reference run's QPs: ``replay_agree`` [agree] of ``replay_steps``,
          ``replay_max_x_error`` [max xerr] and ``replay_median_x_error`` (scaled solution error
          ‖x − x_ref‖∞ / (1 + ‖x_ref‖∞)), ``replay_worst_violation`` [worst viol],
          ``replay_max_objective_gap`` [obj gap], ``replay_statuses`` (status → count),
          ``median_iterations`` [it med], ``max_iterations``, ``solve_median_us``,
          ``solve_p95_us``, ``solve_max_us`` [solve med/p95/max us];
        - the backend's own closed-loop run against the reference run: ``loop_max_du_diff``
          [max Δu] (largest |u − u_ref|), ``loop_max_y_diff`` [max Δy] (largest |y − y_ref|),
          ``loop_limit_violations`` [viol], ``loop_fallback_steps`` [fallbk],
          ``loop_statuses`` (status → count), ``step_median_us``, ``step_p95_us``,
          ``step_max_us`` (whole controller step).
        """
        import pandas as pd

        names = [f.name for f in fields(LoopCompareRow)]
        return pd.DataFrame([asdict(r) for r in self.rows], columns=names)

    def plot(self) -> Any:
        """Agreement, solve times and the closed-loop runs of every backend; returns the Figure.

        Panels: the largest scaled solution error of each backend on the replayed QPs (log
        scale, the agreement tolerance drawn and labelled); the distribution of its solve
        times [µs]; the first output of every backend's closed-loop run with the set-point.
        Works headless (Agg).
        """
        plt = pyplot()
        ok = [r for r in self.rows if not r.error]
        labels = [r.backend for r in ok]
        fig, axes = plt.subplots(
            3, 1, figsize=(8, 3.0 + 0.5 * max(len(labels), 1) + 3.0),
            gridspec_kw={"height_ratios": [1, 1, 1.2]},
        )
        ax = axes[0]
        pos = np.arange(len(labels))
        err = np.array([max(r.replay_max_x_error, 1e-17) for r in ok])
        ax.barh(pos, err, color="tab:blue", label="largest scaled x error (replay)")
        ax.axvline(self.agree_tol, label=f"agreement tolerance {self.agree_tol:g}", **LIMIT_STYLE)
        ax.set_xscale("log")
        ax.set_yticks(pos, labels)
        ax.invert_yaxis()
        ax.set_xlabel(f"max ‖x−x_ref‖∞ / (1+‖x_ref‖∞) [-]\nreference {self.reference}")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3, which="both", axis="x")
        ax = axes[1]
        times = [self.replay_times.get(k, np.array([np.nan])) * 1e6 for k in labels]
        if labels:
            try:  # Matplotlib ≥ 3.10 names the direction; vert= is deprecated there
                ax.boxplot(times, orientation="horizontal", showfliers=True)
            except TypeError:
                ax.boxplot(times, vert=False, showfliers=True)
            ax.set_yticks(range(1, len(labels) + 1), labels)
            ax.invert_yaxis()
        ax.set_xscale("log")
        ax.set_xlabel("QP solve time per step [µs] (replay of the reference run)")
        ax.grid(alpha=0.3, which="both", axis="x")
        ax = axes[2]
        ref = self.runs.get(self.reference)
        for label, run in self.runs.items():
            style = {"lw": 2.2, "color": "0.6"} if label == self.reference else {"lw": 1.0}
            ref_mark = " (reference)" if label == self.reference else ""
            ax.plot(run.t, run.y_true[:, 0], label=f"{label}{ref_mark}", **style)
        if ref is not None:
            ax.plot(ref.t, ref.r[:, 0], label="set-point", **SETPOINT_STYLE)
            y_names, _, _ = ref._names()
            unit = ref._units(ref.output_units, len(y_names))[0]
            ax.set_ylabel(axis_label(y_names[0], unit))
        else:
            ax.set_ylabel("first output")
        ax.set_xlabel("time [s]")
        ax.legend(fontsize=6, ncol=3, loc="best")
        ax.grid(alpha=0.3)
        fig.suptitle(f"{self.scenario}: backends against {self.reference}", fontsize=10)
        fig.tight_layout()
        return fig


def recorded_problems(ctrl: MPCController, run: ClosedLoopResult) -> list[QPProblem]:
    """The QP of every step of a recorded run (from the logged estimates and inputs).

    A controller that keeps the QPs it solved (a ``solved_problems()`` method, e.g. the NMPC,
    whose matrices change every step) is asked for them instead.
    """
    hook = getattr(ctrl, "solved_problems", None)
    if callable(hook):
        return list(hook())
    f = ctrl.formulation
    u_prev = np.vstack([ctrl.initial_input, run.u[:-1]])
    return [f.problem(rec.x_hat, run.r[k], u_prev[k]) for k, rec in enumerate(ctrl.log)]


def _vectors(prob: QPProblem) -> dict[str, np.ndarray]:
    return {
        k: getattr(prob, k) for k in ("q", "h", "b", "lb", "ub") if getattr(prob, k) is not None
    }


def _same_matrices(a: QPProblem, b: QPProblem) -> bool:
    """Whether two QPs share their matrices (then a backend is updated, not rebuilt)."""
    for key in ("P", "G", "A", "lb", "ub"):
        x, y = getattr(a, key), getattr(b, key)
        if x is y:
            continue
        if key in ("lb", "ub"):
            if (x is None) != (y is None):
                return False
            continue
        if x is None or y is None or x.shape != y.shape or not np.array_equal(x, y):
            return False
    return True


def _load(backend: Any, name: str, settings: Any, prob: QPProblem) -> Any:
    """``backend`` updated with the vectors of ``prob``, or a new one when its matrices differ."""
    from mpc_casadi.qp.solvers import make_backend

    if backend is None or not _same_matrices(backend.problem, prob):
        return make_backend(name, prob, settings)
    backend.update(**_vectors(prob))
    return backend


def _scaled_error(x: np.ndarray, ref: np.ndarray) -> float:
    if not np.all(np.isfinite(x)):
        return float("inf")
    return float(np.max(np.abs(x - ref))) / (1.0 + float(np.max(np.abs(ref))))


def _replay(
    spec: BackendSpec, problems: list[QPProblem], refs: list[np.ndarray], ref_obj: list[float]
) -> dict[str, Any]:
    backend = None
    xerr, viol, gaps, times, iters, statuses = [], [], [], [], [], {}
    for prob, x_ref, f_ref in zip(problems, refs, ref_obj, strict=True):
        backend = _load(backend, spec.name, spec.settings, prob)
        t0 = time.perf_counter()
        sol = backend.solve()
        times.append(time.perf_counter() - t0)
        statuses[sol.status.value] = statuses.get(sol.status.value, 0) + 1
        iters.append(sol.iterations)
        xerr.append(_scaled_error(sol.x, x_ref))
        viol.append(sol.residuals.primal)
        gaps.append(
            abs(sol.objective - f_ref) / (1 + abs(f_ref))
            if np.isfinite(sol.objective)
            else float("inf")
        )
    return {
        "xerr": np.array(xerr),
        "viol": np.array(viol),
        "gap": np.array(gaps),
        "times": np.array(times),
        "iters": np.array(iters),
        "statuses": statuses,
    }


def compare_closed_loop(
    scenario: Scenario,
    backends: Sequence[str | BackendSpec] | None = None,
    *,
    reference: str | None = None,
    agree_tol: float = 1e-5,
    progress: bool = False,
) -> LoopCompareResult:
    """Run ``scenario`` with every backend and score them against a reference backend.

    The reference (default: the first of ``qpsolvers:quadprog``, ``qpsolvers:daqp``, … that is
    installed) runs the scenario first; its QPs are then replayed through every backend, and
    every backend also runs the scenario in closed loop. A backend that raises is reported with
    its error, never silently dropped.
    """
    from tqdm import tqdm

    from mpc_casadi.qp.crossval import default_specs
    from mpc_casadi.qp.solvers import available_backends

    specs = [BackendSpec.of(b) for b in (default_specs() if backends is None else backends)]
    if not specs:
        raise ValidationError("no backends to compare")
    ref_name = reference or pick_reference(available_backends())
    if ref_name is None:
        raise ValidationError("no reference backend available: install quadprog or daqp")
    ref_spec = BackendSpec(ref_name, ref_name)
    ref_ctrl = scenario.make_controller(ref_spec)
    ref_run = run_closed_loop(
        ref_ctrl,
        scenario.make_simulator(),
        scenario.setpoint,
        scenario.steps,
        events=scenario.events,
    )
    problems = recorded_problems(ref_ctrl, ref_run)
    refs, ref_obj = [], []
    ref_backend = None
    for prob in problems:
        ref_backend = _load(ref_backend, ref_name, None, prob)
        sol = ref_backend.solve()
        refs.append(sol.x.copy())
        ref_obj.append(sol.objective)
    result = LoopCompareResult(
        scenario.name, ref_name, [], {ref_name: ref_run}, agree_tol=agree_tol
    )
    for spec in tqdm(specs, desc="backends", unit="backend", disable=not progress):
        try:
            rep = _replay(spec, problems, refs, ref_obj)
            ctrl = scenario.make_controller(spec)
            run = run_closed_loop(
                ctrl,
                scenario.make_simulator(),
                scenario.setpoint,
                scenario.steps,
                events=scenario.events,
            )
        except Exception as exc:  # report, never drop: a backend that crashes is a result too
            result.rows.append(_failed_row(spec.label, f"{type(exc).__name__}: {exc}"))
            continue
        result.runs[spec.label] = run
        result.replay_times[spec.label] = rep["times"]
        loop_statuses: dict[str, int] = {}
        for s in run.statuses:
            loop_statuses[s] = loop_statuses.get(s, 0) + 1
        finite_x = rep["xerr"][np.isfinite(rep["xerr"])]
        result.rows.append(
            LoopCompareRow(
                backend=spec.label,
                replay_agree=int(np.sum(rep["xerr"] <= agree_tol)),
                replay_steps=len(problems),
                replay_max_x_error=float(rep["xerr"].max()),
                replay_median_x_error=float(np.median(finite_x)) if finite_x.size else math.inf,
                replay_worst_violation=float(
                    np.max(rep["viol"][np.isfinite(rep["viol"])], initial=0.0)
                ),
                replay_max_objective_gap=float(rep["gap"].max()),
                replay_statuses=rep["statuses"],
                median_iterations=float(np.median(rep["iters"])),
                max_iterations=int(rep["iters"].max()),
                solve_median_us=1e6 * float(np.median(rep["times"])),
                solve_p95_us=1e6 * float(np.percentile(rep["times"], 95)),
                solve_max_us=1e6 * float(rep["times"].max()),
                loop_max_du_diff=float(np.max(np.abs(run.u - ref_run.u))),
                loop_max_y_diff=float(np.max(np.abs(run.y_true - ref_run.y_true))),
                loop_limit_violations=run.limit_violations(),
                loop_fallback_steps=sum(s != "qp" for s in run.sources),
                loop_statuses=loop_statuses,
                step_median_us=1e6 * float(np.median(run.step_time)),
                step_p95_us=1e6 * float(np.percentile(run.step_time, 95)),
                step_max_us=1e6 * float(run.step_time.max()),
            )
        )
    return result


def _failed_row(label: str, error: str) -> LoopCompareRow:
    """A row for a backend that raised: counts 0, measurements NaN, the error kept."""
    empty = {"int": 0, "float": float("nan"), "dict[str, int]": {}}
    values = {f.name: empty[f.type] for f in fields(LoopCompareRow) if f.type in empty}
    values.update(backend=label, error=error)
    return LoopCompareRow(**values)


def step_time_vs_horizon(
    make_controller: Callable[[BackendSpec, int], MPCController],
    measurements: np.ndarray,
    setpoints: np.ndarray,
    horizons: Sequence[int],
    backends: Sequence[str | BackendSpec],
    *,
    progress: bool = False,
) -> dict[str, dict[int, float]]:
    """Median ``make_step`` time (s) per backend and horizon, replaying recorded measurements."""
    from tqdm import tqdm

    out: dict[str, dict[int, float]] = {}
    jobs = [(BackendSpec.of(b), n) for b in backends for n in horizons]
    for spec, n in tqdm(jobs, desc="step time vs Np", unit="run", disable=not progress):
        ctrl = make_controller(spec, n)
        times = []
        for y, r in zip(measurements, setpoints, strict=True):
            t0 = time.perf_counter()
            ctrl.make_step(y, r)
            times.append(time.perf_counter() - t0)
        out.setdefault(spec.label, {})[n] = float(np.median(times))
    return out


def write_outputs(
    result: LoopCompareResult, out: Path, horizon_times: dict[str, dict[int, float]] | None = None
) -> dict[str, Path]:
    """CSV, JSON and plots (solve-time distributions; step time against Np)."""
    from mpc_casadi.sim.plotting import _pyplot

    out.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    rows = [asdict(r) for r in result.rows]
    files["csv"] = out / "compare.csv"
    with files["csv"].open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for row in rows:
            w.writerow({k: json.dumps(v) if isinstance(v, dict) else v for k, v in row.items()})
    files["json"] = out / "compare.json"
    files["json"].write_text(
        json.dumps(
            jsonable(
                {
                    "scenario": result.scenario,
                    "reference": result.reference,
                    "agree_tol": result.agree_tol,
                    "rows": rows,
                    "step_time_vs_np_s": horizon_times or {},
                }
            ),
            indent=2,
        )
    )
    plt = _pyplot()
    labels = list(result.replay_times)
    fig, ax = plt.subplots(figsize=(9, 0.35 * len(labels) + 1.5))
    times = [result.replay_times[k] * 1e6 for k in labels]
    try:  # Matplotlib ≥ 3.10 names the direction; vert= is deprecated there
        ax.boxplot(times, orientation="horizontal", showfliers=True)
    except TypeError:
        ax.boxplot(times, vert=False, showfliers=True)
    ax.set_yticks(range(1, len(labels) + 1), labels)
    ax.set_xscale("log")
    ax.set_xlabel("QP solve time per step [µs] (replay of the reference run)")
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    files["solve_times"] = out / "solve_time_distribution.png"
    fig.savefig(files["solve_times"], dpi=120)
    plt.close(fig)
    if horizon_times:
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for label, by_n in horizon_times.items():
            ns = sorted(by_n)
            ax.plot(ns, [by_n[n] * 1e6 for n in ns], marker="o", label=label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("prediction horizon Np")
        ax.set_ylabel("median controller step [µs]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        fig.tight_layout()
        files["step_vs_np"] = out / "step_time_vs_np.png"
        fig.savefig(files["step_vs_np"], dpi=120)
        plt.close(fig)
    return files
