"""Where the cases run: in-process, Dask's local schedulers, a LocalCluster or a remote cluster."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.studies.runner import run_cases
from mpc_casadi.studies.spec import case_id, case_seed

SCHEDULERS = ("serial", "threads", "processes", "local")
"""``serial``: this process; ``threads``/``processes``: Dask's local schedulers (a thread pool,
a process pool); ``local``: a ``distributed.LocalCluster`` of worker processes. Anything of the
form ``tcp://HOST:PORT`` (or ``tls://``…) connects to an existing Dask scheduler."""

ADDRESS_ENV = "DASK_SCHEDULER_ADDRESS"

Job = tuple[dict[str, Any], dict[str, Any]]

RETRIES = 3
"""How often a batch runs again after its worker died (Dask ``retries``; process pools: a new
pool). A batch that still fails becomes error rows, which a resumed study runs again."""


def resolve_scheduler(scheduler: str | None) -> str:
    """``scheduler``, or ``$DASK_SCHEDULER_ADDRESS``, or ``"local"``; validated."""
    name = scheduler or os.environ.get(ADDRESS_ENV) or "local"
    if "://" in name:
        return name
    if name not in SCHEDULERS:
        raise ValidationError(
            f"scheduler must be one of {SCHEDULERS} or a scheduler address such as "
            f"tcp://HOST:PORT, got {name!r}"
        )
    return name


@dataclass
class Execution:
    """What ran where: scheduler, worker count and CPU seconds used by the workers."""

    scheduler: str
    workers: int
    worker_cpu_s: float = float("nan")
    dashboard: str = ""
    notes: list[str] = field(default_factory=list)


def _process_cpu() -> float:
    return time.process_time()


def _error_rows(batch: list[Job], exc: BaseException) -> list[dict[str, Any]]:
    """Rows for a batch whose worker died: each case carries the error."""
    rows = []
    for params, settings in batch:
        row = {
            "case_id": case_id(dict(params) | {"_settings": dict(settings)}),
            "case_seed": case_seed(params),
            **params,
            "error": f"worker failed: {type(exc).__name__}: {exc}",
        }
        rows.append(row)
    return rows


@contextmanager
def batches_runner(
    scheduler: str, workers: int | None
) -> Iterator[tuple[Any, Execution]]:
    """Yield ``(run, execution)`` where ``run(batches)`` iterates lists of rows as they finish."""
    ncpu = os.cpu_count() or 1
    n = workers or ncpu
    if scheduler == "serial":
        ex = Execution("serial", 1)
        cpu0 = time.process_time()

        def run_serial(batches: list[list[Job]]) -> Iterator[list[dict[str, Any]]]:
            for b in batches:
                yield run_cases(b)

        yield run_serial, ex
        ex.worker_cpu_s = time.process_time() - cpu0
        return
    if scheduler in ("threads", "processes"):
        from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

        import dask

        pool_type = ThreadPoolExecutor if scheduler == "threads" else ProcessPoolExecutor
        ex = Execution(scheduler, n)
        pools = [pool_type(n)]

        def run_local(batches: list[list[Job]]) -> Iterator[list[dict[str, Any]]]:
            wave = 2 * n
            for i in range(0, len(batches), wave):
                chunk = batches[i : i + wave]
                for attempt in range(RETRIES + 1):
                    tasks = [dask.delayed(run_cases)(b) for b in chunk]
                    try:
                        results = dask.compute(*tasks, scheduler=scheduler, pool=pools[-1])
                        break
                    except Exception as exc:  # a dead pool process breaks the whole pool
                        pools[-1].shutdown(wait=False, cancel_futures=True)
                        pools.append(pool_type(n))
                        if attempt == RETRIES:
                            results = tuple(_error_rows(b, exc) for b in chunk)
                        else:
                            ex.notes.append(f"a pool worker failed ({type(exc).__name__}): retried")
                yield from results

        try:
            yield run_local, ex
        finally:
            pools[-1].shutdown(wait=True)
        return
    from distributed import Client, LocalCluster, as_completed

    if scheduler == "local":
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            host="127.0.0.1",
        )
        client = Client(cluster)
    else:
        cluster = None
        client = Client(scheduler)
    try:
        info = client.scheduler_info()
        nworkers = len(info.get("workers", {})) or n
        ex = Execution(scheduler, nworkers, dashboard=client.dashboard_link or "")
        cpu0 = client.run(_process_cpu)

        def run_dist(batches: list[list[Job]]) -> Iterator[list[dict[str, Any]]]:
            # retries: a batch whose worker died (or raised) runs again on another worker
            futures = {
                client.submit(run_cases, b, pure=False, retries=RETRIES): b for b in batches
            }
            for fut in as_completed(futures):
                try:
                    rows = fut.result()
                except Exception as exc:  # a dead worker: its cases become error rows
                    rows = _error_rows(futures[fut], exc)
                fut.release()
                yield rows

        yield run_dist, ex
        try:
            cpu1 = client.run(_process_cpu)
        except Exception as exc:  # a worker went away at the end: no CPU figure, no abort
            ex.notes.append(f"worker CPU time not available: {type(exc).__name__}")
            return
        ex.worker_cpu_s = float(sum(cpu1[w] - cpu0.get(w, 0.0) for w in cpu1 if w in cpu0))
        if set(cpu1) != set(cpu0):
            ex.notes.append("workers changed during the study: worker CPU time is partial")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
