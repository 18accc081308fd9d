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
    )
