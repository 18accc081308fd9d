"""QP-level cross-validation: run backends on the same QPs, score them like the public benchmark."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.qp.problem import QPProblem, QPSolution

#: The benchmark's low / mid / high accuracy tolerances (primal, dual residual and gap alike).
TOLERANCES: tuple[float, ...] = (1e-3, 1e-6, 1e-9)

#: Reference backends in order of preference (active-set solvers, exact at the optimum).
REFERENCE_PREFERENCE = ("qpsolvers:quadprog", "qpsolvers:daqp", "casadi:qpoases", "proxqp")


@dataclass(frozen=True)
class BackendSpec:
    """One backend configuration to run: a row label, a registry name and optional settings."""

    label: str
    name: str
    settings: Any = None

    @classmethod
    def of(cls, spec: str | BackendSpec) -> BackendSpec:
        """Return ``spec`` as a BackendSpec (a plain name becomes ``BackendSpec(name, name)``)."""
        if isinstance(spec, BackendSpec):
            return spec
        if isinstance(spec, str):
            return cls(spec, spec)
        raise ValidationError(f"a backend spec must be a name or BackendSpec, got {spec!r}")


def default_specs() -> list[BackendSpec]:
    """Every available backend with default settings, plus Hildreth's paper preset."""
    from mpc_casadi.qp.solvers import available_backends
    from mpc_casadi.qp.solvers.hildreth import HildrethSettings

    specs = [BackendSpec(name, name) for name in available_backends()]
    specs.insert(1, BackendSpec("hildreth[paper]", "hildreth", HildrethSettings.paper()))
    return specs


@dataclass
class CrossvalRow:
    """Outcome of one backend on one QP.

    ``success`` maps each tolerance to whether the point has primal residual, dual residual and
    duality gap all ≤ tol (the benchmark's rule, residuals recomputed by the toolkit). ``x_error``
    is ‖x − x_ref‖∞ / (1 + ‖x_ref‖∞) and ``objective_gap`` |f − f_ref| / (1 + |f_ref|) against
    the reference backend (NaN without a reference). Times are seconds; ``solve_time`` is the
    median over repeats of cold solves.
    """

    problem: str
    backend: str
    status: str
    native_status: str
    success: dict[float, bool]
    primal_residual: float
    dual_residual: float
    duality_gap: float
    objective: float
    x_error: float
    objective_gap: float
    iterations: int
    solve_time: float
    native_solve_time: float
    setup_time: float

    def flat(self) -> dict[str, Any]:
        """Return a flat dict (one column per tolerance) for CSV output."""
        d = asdict(self)
        succ = d.pop("success")
        for tol, ok in succ.items():
            d[f"success_{tol:g}"] = ok
        return d


@dataclass
class BackendSummary:
    """Aggregate of one backend over all problems.

    ``worst_violation`` and ``max_x_error`` are taken over the problems where the backend
    returned a finite point; ``statuses`` counts every outcome.
    """

    backend: str
    n_problems: int
    success: dict[float, int]
    agree: int
    worst_violation: float
    max_x_error: float
    median_iterations: float
    median_time: float
    p95_time: float
    max_time: float
    statuses: dict[str, int] = field(default_factory=dict)


CROSSVAL_COLUMNS: dict[str, str] = {
    "backend": "backend label (registry name, or the label of a BackendSpec)",
    "ok@TOL": "problems solved to accuracy TOL: primal residual, dual residual and duality gap "
    "all ≤ TOL (recomputed by the toolkit), out of the problems",
    "agree": "problems whose solution agrees with the reference backend's, "
    "‖x−x_ref‖∞ / (1+‖x_ref‖∞) ≤ agree_tol",
    "worst viol": "largest constraint violation (primal residual) of any finite answer",
    "max xerr": "largest scaled solution error ‖x−x_ref‖∞ / (1+‖x_ref‖∞)",
    "iters": "median solver iterations",
    "med ms / p95 ms / max ms": "solve time per problem [ms] (median over repeats of cold "
    "solves, setup not timed): median, 95th percentile and maximum over the problems",
}
"""What each column of :meth:`CrossvalResult.table` means."""


def column_legend(columns: Mapping[str, str], width: int = 100) -> str:
    """A table's column legend: each column name and its meaning, wrapped to ``width``."""
    import textwrap

    name_w = max(len(k) for k in columns)
    return "\n".join(
        textwrap.fill(
            v,
            width,
            initial_indent=f"  {k:<{name_w}}  ",
            subsequent_indent=" " * (name_w + 4),
            break_on_hyphens=False,
        )
        for k, v in columns.items()
    )


@dataclass
class CrossvalResult:
    """All rows plus per-backend summaries and the settings of the run.

    Look at it with ``print(result)`` (a few summary lines), :meth:`table` (the columns are
    explained by :data:`CROSSVAL_COLUMNS` / :meth:`legend`), :meth:`plot` and :meth:`to_frame`
    (one row per backend; :meth:`rows_frame` has one row per problem and backend).
    """

    rows: list[CrossvalRow]
    summaries: list[BackendSummary]
    reference: str | None
    agree_tol: float
    tolerances: tuple[float, ...] = TOLERANCES

    def table(self) -> str:
        """Return the summaries as a fixed-width text table."""
        tol_cols = "".join(f"{'ok@' + format(t, 'g'):>9}" for t in self.tolerances)
        head = (
            f"{'backend':22}{tol_cols}{'agree':>7}{'worst viol':>12}{'max xerr':>10}"
            f"{'iters':>7}{'med ms':>9}{'p95 ms':>9}{'max ms':>9}"
        )
        lines = [head, "-" * len(head)]
        for s in self.summaries:
            succ = "".join(f"{s.success[t]:>6}/{s.n_problems:<2}" for t in self.tolerances)
            lines.append(
                f"{s.backend:22}{succ}{s.agree:>7}{s.worst_violation:>12.1e}{s.max_x_error:>10.1e}"
                f"{s.median_iterations:>7.0f}{s.median_time * 1e3:>9.3f}"
                f"{s.p95_time * 1e3:>9.3f}{s.max_time * 1e3:>9.3f}"
            )
        return "\n".join(lines)

    def legend(self) -> str:
        """What each column of :meth:`table` means (:data:`CROSSVAL_COLUMNS`)."""
        return column_legend(CROSSVAL_COLUMNS)

    def __repr__(self) -> str:
        n_problems = len({r.problem for r in self.rows})
        lines = [
            f"CrossvalResult: {len(self.summaries)} backends × {n_problems} problems, reference "
            f"{self.reference}, agree_tol {self.agree_tol:g}"
        ]
        for t in self.tolerances:
            full = [s.backend for s in self.summaries if s.success[t] == s.n_problems]
            lines.append(f"  solve every problem to {t:g}: {len(full)}/{len(self.summaries)}")
        if self.reference is not None and self.summaries:
            agree = [s.backend for s in self.summaries if s.agree == s.n_problems]
            lines.append(
                f"  agree with {self.reference} on every problem: "
                f"{len(agree)}/{len(self.summaries)}"
            )
        timed = [s for s in self.summaries if math.isfinite(s.median_time)]
        if timed:
            fast = min(timed, key=lambda s: s.median_time)
            lines.append(f"  fastest median solve: {fast.backend} {fast.median_time * 1e3:.3f} ms")
        return "\n".join(lines)

    def to_frame(self) -> Any:
        """One row per backend (its summary over the problems), as a pandas DataFrame.

        Columns: ``backend``; ``n_problems``; ``success_<tol>`` (e.g. ``success_1e-06``): problems
        whose primal residual, dual residual and duality gap are all ≤ tol; ``agree``: problems
        with ‖x − x_ref‖∞ / (1 + ‖x_ref‖∞) ≤ ``agree_tol`` against the reference backend;
        ``worst_violation`` (largest primal residual) and ``max_x_error`` (largest scaled
        solution error) over the finite answers; ``median_iterations``; ``median_time_s``,
        ``p95_time_s``, ``max_time_s`` (solve time per problem, seconds); ``statuses`` (status →
        count). The table header names them ``ok@tol``, ``agree``, ``worst viol``,
        ``max xerr``, ``iters``, ``med/p95/max ms`` (:data:`CROSSVAL_COLUMNS`).
        """
        import pandas as pd

        out = []
        for s in self.summaries:
            d = asdict(s)
            succ = d.pop("success")
            row = {"backend": d.pop("backend"), "n_problems": d.pop("n_problems")}
            row.update({f"success_{t:g}": succ[t] for t in self.tolerances})
            for key in ("median_time", "p95_time", "max_time"):
                d[f"{key}_s"] = d.pop(key)
            row.update(d)
            out.append(row)
        return pd.DataFrame(out)

    def rows_frame(self) -> Any:
        """One row per (problem, backend), as a pandas DataFrame.

        The columns are the fields of :class:`CrossvalRow`, with one ``success_<tol>`` column
        per tolerance.
        """
        import pandas as pd

        return pd.DataFrame([r.flat() for r in self.rows])

    def plot(self) -> Any:
        """Success per accuracy level, agreement and solve time per backend; returns the Figure.

        Left: the fraction of problems solved to each tolerance. Middle: the largest scaled
        solution error against the reference (log scale, the agreement tolerance drawn and
        labelled). Right: the median solve time with a bar to the 95th percentile [ms]. Works
        headless (Agg).
        """
        from mpc_casadi.core.figures import LIMIT_STYLE, pyplot

        plt = pyplot()
        labels = [s.backend for s in self.summaries]
        pos = np.arange(len(labels))
        fig, axes = plt.subplots(
            1, 3, figsize=(12, 1.5 + 0.35 * max(len(labels), 1)), sharey=True
        )
        ax = axes[0]
        height = 0.8 / max(len(self.tolerances), 1)
        for i, t in enumerate(self.tolerances):
            frac = [s.success[t] / s.n_problems if s.n_problems else 0.0 for s in self.summaries]
            ax.barh(pos + (i - (len(self.tolerances) - 1) / 2) * height, frac, height,
                    label=f"tol {t:g}")
        ax.set_yticks(pos, labels)
        ax.invert_yaxis()
        ax.set_xlim(0, 1.05)
        ax.set_xlabel("problems solved to tolerance [fraction]")
        ax.legend(fontsize=7, loc="lower left")
        ax.grid(alpha=0.3, axis="x")
        ax = axes[1]
        err = np.array([s.max_x_error for s in self.summaries], dtype=float)
        shown = np.where(np.isfinite(err), np.maximum(err, 1e-17), np.nan)
        ax.barh(pos, shown, color="tab:blue", label="largest scaled x error")
        ax.axvline(self.agree_tol, label=f"agreement tolerance {self.agree_tol:g}", **LIMIT_STYLE)
        ax.set_xscale("log")
        ax.set_xlabel(f"max ‖x−x_ref‖∞ / (1+‖x_ref‖∞) [-]\nreference {self.reference}")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3, which="both", axis="x")
        ax = axes[2]
        med = np.array([s.median_time for s in self.summaries], dtype=float) * 1e3
        p95 = np.array([s.p95_time for s in self.summaries], dtype=float) * 1e3
        ax.barh(pos, med, color="tab:green", label="median")
        ax.errorbar(med, pos, xerr=[np.zeros_like(med), np.maximum(p95 - med, 0.0)], fmt="none",
                    ecolor="k", capsize=3, label="to 95th percentile")
        ax.set_xscale("log")
        ax.set_xlabel("solve time per problem [ms]")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3, which="both", axis="x")
        fig.tight_layout()
        return fig

    def to_json(self) -> dict[str, Any]:
        """Return a JSON-serialisable dict (non-finite floats become null)."""
        return jsonable(
            {
                "reference": self.reference,
                "agree_tol": self.agree_tol,
                "tolerances": list(self.tolerances),
                "summaries": [asdict(s) for s in self.summaries],
                "rows": [asdict(r) for r in self.rows],
            }
        )


def jsonable(obj: Any) -> Any:
    """Return ``obj`` with non-finite floats as None and float keys as strings (for JSON)."""
    if isinstance(obj, dict):
        return {(f"{k:g}" if isinstance(k, float) else k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _as_named(problems: QPProblem | Sequence[QPProblem] | Mapping[str, QPProblem]) -> dict:
    if isinstance(problems, QPProblem):
        return {"qp0": problems}
    if isinstance(problems, Mapping):
        return dict(problems)
    return {f"qp{i}": p for i, p in enumerate(problems)}


def pick_reference(names: Iterable[str]) -> str | None:
    """Return the preferred reference backend among ``names`` (None if none is available)."""
    names = set(names)
    return next((r for r in REFERENCE_PREFERENCE if r in names), None)


def _solve_timed(spec: BackendSpec, problem: QPProblem, repeats: int) -> QPSolution:
    from mpc_casadi.qp.solvers import make_backend

    times, native = [], []
    sol = None
    for _ in range(repeats):  # a fresh backend each time: cold solves, setup not timed
        sol = make_backend(spec.name, problem, spec.settings).solve()
        times.append(sol.solve_time)
        if "native_solve_time" in sol.info:
            native.append(sol.info["native_solve_time"])
    sol.solve_time = float(np.median(times))
    sol.info["native_solve_time"] = float(np.median(native)) if native else float("nan")
    return sol


def run_crossval(
    problems: QPProblem | Sequence[QPProblem] | Mapping[str, QPProblem],
    backends: Sequence[str | BackendSpec] | None = None,
    *,
    reference: str | None = "auto",
    repeats: int = 1,
    agree_tol: float = 1e-5,
    tolerances: tuple[float, ...] = TOLERANCES,
) -> CrossvalResult:
    """Solve every problem with every backend and score the answers.

    Parameters
    ----------
    problems
        One QP, a list (named ``qp0``, ``qp1``, …) or a ``{name: QPProblem}`` mapping.
    backends
        Names or :class:`BackendSpec` s; default :func:`default_specs`.
    reference
        Backend whose verified SOLVED answer defines x_ref and f_ref; ``"auto"`` picks from
        :data:`REFERENCE_PREFERENCE`, ``None`` disables the comparison.
    repeats
        Cold solves per problem and backend; the row's time is their median.
    agree_tol
        A backend agrees with the reference on a problem when ``x_error`` ≤ agree_tol.
    tolerances
        Accuracy levels of the success columns.

    Returns
    -------
    CrossvalResult

    """
    from mpc_casadi.qp.solvers import available_backends

    named = _as_named(problems)
    specs = [BackendSpec.of(b) for b in (default_specs() if backends is None else backends)]
    if repeats < 1:
        raise ValidationError(f"repeats must be ≥ 1, got {repeats}")
    if reference == "auto":
        reference = pick_reference(available_backends())
    refs: dict[str, QPSolution | None] = {}
    if reference is not None:
        for name, prob in named.items():
            sol = _solve_timed(BackendSpec(reference, reference), prob, 1)
            refs[name] = sol if sol.is_solved else None
    rows = []
    for spec in specs:
        for name, prob in named.items():
            sol = _solve_timed(spec, prob, repeats)
            rows.append(_row(name, spec.label, prob, sol, refs.get(name), tolerances))
    summaries = [
        _summary(label, [r for r in rows if r.backend == label], agree_tol, tolerances)
        for label in dict.fromkeys(s.label for s in specs)
    ]
    return CrossvalResult(rows, summaries, reference, agree_tol, tolerances)


def _row(
    name: str,
    label: str,
    prob: QPProblem,
    sol: QPSolution,
    ref: QPSolution | None,
    tolerances: tuple[float, ...],
) -> CrossvalRow:
    res = sol.residuals
    usable = sol.status.has_iterate and bool(np.all(np.isfinite(sol.x)))
    x_err = obj_gap = float("nan")
    if ref is not None:
        if usable:
            x_err = float(np.max(np.abs(sol.x - ref.x), initial=0.0)) / (
                1.0 + float(np.max(np.abs(ref.x), initial=0.0))
            )
            obj_gap = abs(sol.objective - ref.objective) / (1.0 + abs(ref.objective))
        else:
            x_err = obj_gap = float("inf")
    return CrossvalRow(
        problem=name, backend=label, status=sol.status.value, native_status=sol.native_status,
        success={t: usable and res.within(t) for t in tolerances},
        primal_residual=res.primal, dual_residual=res.dual, duality_gap=res.gap,
        objective=sol.objective, x_error=x_err, objective_gap=obj_gap,
        iterations=sol.iterations, solve_time=sol.solve_time,
        native_solve_time=float(sol.info.get("native_solve_time", float("nan"))),
        setup_time=sol.setup_time,
    )


def _summary(
    label: str, rows: list[CrossvalRow], agree_tol: float, tolerances: tuple[float, ...]
) -> BackendSummary:
    times = np.array([r.solve_time for r in rows])
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    x_errs = [r.x_error for r in rows if math.isfinite(r.x_error)]
    viols = [r.primal_residual for r in rows if math.isfinite(r.primal_residual)]
    return BackendSummary(
        backend=label,
        n_problems=len(rows),
        success={t: sum(r.success[t] for r in rows) for t in tolerances},
        agree=sum(r.x_error <= agree_tol for r in rows),
        worst_violation=max(viols, default=float("nan")),
        max_x_error=max(x_errs, default=float("nan")),
        median_iterations=float(np.median([r.iterations for r in rows])) if rows else 0.0,
        median_time=float(np.median(times)) if rows else float("nan"),
        p95_time=float(np.percentile(times, 95)) if rows else float("nan"),
        max_time=float(times.max()) if rows else float("nan"),
        statuses=statuses,
    )


def write_csv(rows: Sequence[CrossvalRow], path: str | Path) -> Path:
    """Write one CSV line per (problem, backend) row; return the path."""
    path = Path(path)
    flat = [r.flat() for r in rows]
    with path.open("w", newline="") as fh:
        if flat:
            writer = csv.DictWriter(fh, fieldnames=list(flat[0]))
            writer.writeheader()
            writer.writerows(flat)
    return path


def write_json(result: CrossvalResult, path: str | Path) -> Path:
    """Write the whole result (summaries and rows) as JSON; return the path."""
    path = Path(path)
    path.write_text(json.dumps(result.to_json(), indent=1))
    return path
