"""Run a study: cases batched onto a scheduler, rows streamed to the store, resumable."""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpc_casadi.core.validation import positive_int
from mpc_casadi.studies.runner import result_columns
from mpc_casadi.studies.schedulers import Execution, batches_runner, resolve_scheduler
from mpc_casadi.studies.spec import Study, case_id
from mpc_casadi.studies.store import ResultStore, parameter_types, result_schema


@dataclass
class StudyResult:
    """The rows of a study and how it ran.

    ``table`` is a pandas DataFrame, one row per case in study order. ``cores_used`` is the
    CPU time of the workers divided by the wall time of the run.
    """

    table: Any
    case_cpu_s: float
    files: dict[str, Path]
    n_cases: int
    n_run: int
    n_skipped: int
    n_failed: int
    wall_s: float
    execution: Execution
    notes: list[str] = field(default_factory=list)
    swept: list[str] = field(default_factory=list)
    name: str = "study"

    @property
    def cores_used(self) -> float:
        """CPU seconds per wall second during the run.

        The worker processes' CPU time when the scheduler reports it (distributed, serial),
        else the sum of the cases' thread CPU time.
        """
        cpu = self.execution.worker_cpu_s
        if not cpu == cpu:  # NaN: not reported
            cpu = self.case_cpu_s
        return cpu / self.wall_s if self.wall_s > 0 else float("nan")

    def to_frame(self) -> Any:
        """The rows as a pandas DataFrame (a copy)."""
        return self.table.copy()

    def summary_table(self) -> Any:
        """Median, min and max of the main metrics over the successful cases (a DataFrame)."""
        import pandas as pd

        t = self.table
        ok = t[t["error"].fillna("") == ""] if "error" in t.columns else t
        rows = []
        for col, label in SUMMARY_METRICS.items():
            if col in ok.columns and len(ok):
                v = pd.to_numeric(ok[col], errors="coerce")
                rows.append({"metric": label, "median": v.median(), "min": v.min(),
                             "max": v.max(), "n/a": int(v.isna().sum())})
        return pd.DataFrame(rows, columns=["metric", "median", "min", "max", "n/a"])

    def __repr__(self) -> str:
        steps = ""
        if "controller_step" in self.table.columns:
            counts = self.table["controller_step"].fillna("-").value_counts()
            steps = "; controller step: " + ", ".join(f"{k} {v}" for k, v in counts.items())
        head = f"StudyResult({self.name!r}: {self.summary()}{steps})"
        table = self.summary_table()
        if table.empty:
            return head
        body = table.to_string(index=False, float_format=lambda v: f"{v:.4g}")
        return head + "\n" + body

    def plot(self, x: str | None = None, y: str | None = None, metric: str = "overshoot_pct",
             ax: Any = None) -> Any:
        """Overshoot against settling of every case, coloured by the first swept parameter.

        With ``x`` (and optionally ``y``) the ``metric`` is drawn against those parameters
        instead (a scatter, coloured by ``y``). Returns the axes.
        """
        import matplotlib.pyplot as plt

        if ax is None:
            _, ax = plt.subplots(figsize=(6.4, 4.4))
        t = self.table
        ok = t[t["error"].fillna("") == ""] if "error" in t.columns else t
        colour = y if x is not None else (self.swept[0] if self.swept else None)
        if x is None:
            xs, ys = ok.get("settling_s"), ok.get(metric)
            ax.set_xlabel(METRIC_UNITS["settling_s"])
        else:
            xs, ys = ok[x], ok[metric]
            ax.set_xlabel(x)
        c = None
        if colour is not None and colour in ok.columns and _numeric(ok[colour]):
            c = ok[colour].astype(float)
        kw = {"c": c, "cmap": "viridis"} if c is not None else {}
        sc = ax.scatter(xs, ys, s=16, label=f"{len(ok)} cases", **kw)
        if c is not None:
            ax.figure.colorbar(sc, ax=ax, label=colour)
        failed = len(t) - len(ok)
        if failed:
            ax.plot([], [], "x", c="r", label=f"{failed} failed (not drawn)")
        ax.set_ylabel(METRIC_UNITS.get(metric, metric))
        ax.set_title(f"{self.name}: {len(t)} cases")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        return ax

    def write_maps(self, folder: str | Path | None = None) -> list[Path]:
        """Heat maps over the first two swept numeric parameters (one file), else a scatter.

        Written to ``folder`` (default: the study folder) as ``map_<x>_<y>.png`` or
        ``cases.png``.
        """
        import matplotlib

        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        from mpc_casadi.studies.maps import plot_maps

        out = Path(folder) if folder is not None else self.files["parquet"].parent
        numeric = [k for k in self.swept if k in self.table.columns
                   and _numeric(self.table[k]) and self.table[k].nunique() > 1]
        metrics = [m for m in ("overshoot_pct", "settling_s") if m in self.table.columns]
        if len(numeric) >= 2 and metrics:
            x, y = numeric[:2]
            return [plot_maps(self.table, x, y, out / f"map_{x}_{y}.png", metrics=metrics,
                              title=self.name)]
        ax = self.plot()
        ax.figure.tight_layout()
        path = out / "cases.png"
        ax.figure.savefig(path, dpi=120)
        plt.close(ax.figure)
        return [path]

    @property
    def quarantined(self) -> list[str]:
        """Notes naming the part files that could not be read and were moved aside."""
        return [n for n in self.notes if "quarantined" in n]

    def summary(self) -> str:
        """One line: cases, failures (rows with an error in the table), wall time, cores."""
        text = (
            f"{self.n_cases} cases ({self.n_run} run, {self.n_skipped} already done, "
            f"{self.n_failed} failed) in {self.wall_s:.1f} s on {self.execution.scheduler} "
            f"({self.execution.workers} workers, cores used {self.cores_used:.2f})"
        )
        if self.quarantined:
            text += f"; {len(self.quarantined)} unreadable part file(s) quarantined"
        return text


SUMMARY_METRICS = {
    "overshoot_pct": "overshoot [%]",
    "settling_s": "settling [s]",
    "at_limit_pct": "at a limit [% of samples]",
    "median_step_us": "controller step, median [µs]",
    "controller_cpu_s": "controller CPU per case [s]",
    "plant_cpu_s": "plant CPU per case [s]",
    "cpu_s": "CPU per case [s]",
}
METRIC_UNITS = {
    "overshoot_pct": "overshoot [% of step]",
    "settling_s": "settling time to ±10 % [s]",
    "at_limit_pct": "samples at a limit [%]",
    "iae": "integral of |error| [unit·s]",
}


def _numeric(col: Any) -> bool:
    import pandas as pd

    return bool(pd.api.types.is_numeric_dtype(col)) and not pd.api.types.is_bool_dtype(col)


def _batch_size(n_jobs: int, workers: int) -> int:
    """About eight batches per worker, at most 25 cases each (rows reach disk often)."""
    return max(1, min(25, n_jobs // max(1, 8 * workers)))


def run_study(
    study: Study | str | Path,
    out: str | Path | None = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    resume: bool = True,
    retry_failed: bool = True,
    batch_size: int | None = None,
    on_rows: Callable[[list[dict[str, Any]]], None] | None = None,
) -> StudyResult:
    """Run every case of a study and write ``results.parquet`` and ``summary.csv``.

    Parameters
    ----------
    study
        A :class:`Study` or the path of a study TOML file.
    out
        Output folder (default: a new temporary folder). Rows are written to ``out/parts`` as
        cases finish; with ``resume`` the cases already there are skipped.
    scheduler
        ``"serial"``, ``"threads"``, ``"processes"``, ``"local"`` (a ``LocalCluster`` of
        worker processes, the default) or a Dask scheduler address ``tcp://HOST:PORT``
        (default from ``$DASK_SCHEDULER_ADDRESS``).
    workers
        Worker processes or threads for the local schedulers (default: all cores).
    progress
        Show a tqdm progress bar.
    resume
        Skip cases whose rows are already in ``out``.
    retry_failed
        On resume, run again the cases whose rows carry an error (default); ``False`` keeps
        them (they still count as failed in the summary).
    batch_size
        Cases per task (default: about eight tasks per worker, at most 25 cases each).
    on_rows
        Called with each batch of new rows after it is written.

    Returns
    -------
    StudyResult
        The table (every case, including those done before a resume) and run statistics.

    """
    from tqdm import tqdm

    if not isinstance(study, Study):
        study = Study.from_toml(study)
    sched = resolve_scheduler(scheduler)
    if workers is not None:
        workers = positive_int(workers, "workers")
    out_dir = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="mpc_study_"))
    settings = study.settings()
    cases = study.cases()
    if study.controller_step == "auto":
        settings["compile_keys"] = study.compile_keys(cases)
    jobs = [(p, settings) for p in cases]
    ids = [case_id(p | {"_settings": settings}) for p in cases]
    if len(set(ids)) != len(ids):
        raise_dup = len(ids) - len(set(ids))
        notes = [f"{raise_dup} duplicate case(s) in the study: each runs once"]
    else:
        notes = []
    n_seg = max(1, len(study.scenario.setpoints))
    factory = study.case_factory
    metrics = result_columns(n_seg) if factory is None else factory.metric_columns(n_seg)
    store = ResultStore(out_dir, result_schema(parameter_types(cases), metrics))
    if not resume:
        for part in store.parts.glob("part-*.parquet"):
            part.unlink()
    done = store.done_ids(include_failed=not retry_failed) if resume else set()
    notes += [
        f"unreadable part file quarantined, its cases run again: {q}" for q in store.quarantined
    ]
    seen: set[str] = set()
    todo = []
    for cid, job in zip(ids, jobs, strict=True):
        if cid not in done and cid not in seen:
            todo.append(job)
        seen.add(cid)
    n_workers = 1 if sched == "serial" else (workers or os.cpu_count() or 1)
    size = batch_size or _batch_size(len(todo), n_workers)
    batches = [todo[i : i + size] for i in range(0, len(todo), size)]
    case_cpu = 0.0
    t0 = time.perf_counter()
    with batches_runner(sched, workers) as (run, execution):
        bar = tqdm(
            total=len(todo), desc=f"study {study.name}", unit="case", disable=not progress
        )
        for rows in run(batches):
            store.write(rows)
            case_cpu += sum(float(r.get("cpu_s") or 0.0) for r in rows)
            bar.update(len(rows))
            if on_rows is not None:
                on_rows(rows)
        bar.close()
        wall = time.perf_counter() - t0
    files = store.finalize(order=ids)
    notes += [
        f"unreadable part file quarantined: {q}"
        for q in store.quarantined
        if not any(str(q) in n for n in notes)
    ]
    import pandas as pd

    table = pd.read_parquet(files["parquet"])
    n_failed = int((table["error"].fillna("") != "").sum())
    return StudyResult(
        table=table,
        case_cpu_s=case_cpu,
        files=files,
        n_cases=len(set(ids)),
        n_run=len(todo),
        n_skipped=len(set(ids)) - len(todo),
        n_failed=n_failed,
        wall_s=wall,
        execution=execution,
        notes=notes + execution.notes,
        swept=study.swept(),
        name=study.name,
    )
