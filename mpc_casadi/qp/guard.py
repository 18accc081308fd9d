"""Wall-clock guard of QP libraries without a time limit: the solve runs in a killable worker."""

from __future__ import annotations

import atexit
import importlib
import os
import subprocess
import sys
import threading
import time
import weakref
from multiprocessing.connection import Connection, Pipe
from typing import Any

import numpy as np

from mpc_casadi.core.errors import SolverError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.problem import QPProblem, QPSolution

#: Modules a worker imports before it reports ready (the backends that need the guard).
PRELOAD = (
    "mpc_casadi.qp.solvers.proxqp_",
    "mpc_casadi.qp.solvers.qpsolvers_",
    "mpc_casadi.qp.solvers.casadi_",
)

_VECTORS = ("q", "h", "b", "lb", "ub")
#: Seconds before the limit at which an unfinished solve is killed (the kill and the hand-over
#: to the spare worker take about 1–5 ms), so that the whole call ends within the limit.
KILL_MARGIN = 0.01
#: Seconds :meth:`ProcessGuard.wait_ready` waits for a new worker (imports and setup).
STARTUP_TIMEOUT = 60.0


def backend_class(spec: tuple[str, str, Any]) -> type:
    """Resolve a backend class from ``(module, attribute, argument)`` (see ``worker_spec``)."""
    module, attr, arg = spec
    obj = getattr(importlib.import_module(module), attr)
    return obj if arg is None else obj(arg)


def worker_main(fd: int) -> None:
    """Worker loop on the socket ``fd``: one ``setup``, then ``solve`` requests until closed.

    Started as ``python -c`` (never a fork of the caller, never a re-import of its main
    script); it imports :data:`PRELOAD` first, so a spare worker is ready before it is needed.
    """
    conn = Connection(fd)
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:  # an optional library that is not installed
            pass
    backend = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if msg[0] == "setup":
                _, spec, problem, settings = msg
                backend = backend_class(spec)(problem, settings)
                conn.send(("ready", None))
            elif msg[0] == "solve" and backend is not None:
                _, vectors, reset = msg
                changed = {
                    k: v for k, v in vectors.items()
                    if not np.array_equal(v, getattr(backend.problem, k))
                }
                if changed:
                    backend.update(**changed)
                if reset:
                    backend.reset_warm_start()
                conn.send(("ok", backend.raw_solve()))
            else:
                return
        except Exception as exc:  # reported to the parent, which returns it as a status
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


class _Worker:
    """One worker process and its end of the socket pair."""

    def __init__(self) -> None:
        parent, child = Pipe(duplex=True)
        fd = child.fileno()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        code = f"from mpc_casadi.qp.guard import worker_main; worker_main({fd})"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code],
            pass_fds=(fd,), stdin=subprocess.DEVNULL, env=env, close_fds=True,
        )
        child.close()
        self.conn = parent

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        """Kill the process at once; it is reaped later (off the time-critical path)."""
        try:
            self.conn.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.kill()
        _zombies.append(self.proc)


#: Killed workers not yet reaped (reaped when the next spare starts).
_zombies: list[subprocess.Popen] = []


def _reap() -> None:
    for proc in list(_zombies):
        try:
            proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            continue
        _zombies.remove(proc)


_spare_lock = threading.Lock()
_spare: _Worker | None = None


def _new_spare() -> None:
    global _spare
    with _spare_lock:
        if _spare is None or not _spare.alive():
            _spare = _Worker()
    _reap()


def _take_worker() -> _Worker:
    """The idle spare worker (already importing) or a new one; a new spare starts behind it.

    The new spare is started from a thread, so that a restart after a killed solve costs the
    caller only the hand-over, not the start of a process.
    """
    global _spare
    with _spare_lock:
        w = _spare if _spare is not None and _spare.alive() else None
        _spare = None
    if w is None:
        w = _Worker()
    threading.Thread(target=_new_spare, daemon=True).start()
    return w


@atexit.register
def _stop_spare() -> None:
    global _spare
    with _spare_lock:
        if _spare is not None:
            _spare.stop()
            _spare = None


class ProcessGuard:
    """Runs one backend's solves in a worker process and kills it when a solve overruns.

    The worker holds its own instance of the backend (same class, problem and settings), gets
    the current vectors with each solve request and sends back the raw, unverified answer; the
    caller verifies it. When no answer arrives within the time left, the worker is killed (the
    library cannot be interrupted from inside), the solve returns ``TIME_LIMIT`` and a new
    worker is started at once on the current data, so the next solve finds it ready. A worker
    that dies (a crash of the library) gives ``NUMERICAL_ERROR`` and is replaced the same way.
    """

    def __init__(self, spec: tuple[str, str, Any], problem: QPProblem, settings: Any) -> None:
        self.spec = spec
        self.settings = settings
        self.restarts = 0
        self._pending_reset = False
        self._start(problem)

    def _start(self, problem: QPProblem) -> None:
        w = _take_worker()
        w.conn.send(("setup", self.spec, problem, self.settings))
        self._proc, self._conn, self._ready = w.proc, w.conn, False
        self._finalizer = weakref.finalize(self, w.stop)

    def wait_ready(self, timeout: float = STARTUP_TIMEOUT) -> None:
        """Block until the worker has imported the libraries and built its workspace."""
        if not self._ready and self._conn.poll(timeout):
            self._check_ready()

    def _check_ready(self) -> None:
        kind, detail = self._conn.recv()
        if kind != "ready":
            raise SolverError(f"the process guard's worker could not set up the backend: {detail}")
        self._ready = True

    def close(self) -> None:
        """End the worker."""
        self._finalizer()

    def request_reset(self) -> None:
        """Make the next solve start cold (forwarded to the worker's ``reset_warm_start``)."""
        self._pending_reset = True

    def _restart(self, problem: QPProblem) -> None:
        self._finalizer()
        self.restarts += 1
        self._pending_reset = False
        self._start(problem)

    def solve(self, problem: QPProblem, seconds: float, name: str) -> QPSolution:
        """Solve ``problem`` (its current vectors) in the worker within ``seconds``."""
        t0 = time.perf_counter()
        n = problem.n

        def failed(status: SolverStatus, why: str) -> QPSolution:
            return QPSolution(
                x=np.full(n, np.nan), status=status, backend=name, native_status=why,
                info={"guard_restarts": self.restarts},
            )

        deadline = t0 + seconds - min(KILL_MARGIN, 0.1 * seconds)

        def wait() -> bool:
            return self._conn.poll(max(deadline - time.perf_counter(), 0.0))

        try:
            if not self._ready:
                if not wait():  # still starting: no solve was sent, nothing to kill
                    return failed(SolverStatus.TIME_LIMIT, f"worker not ready within {seconds:g} s")
                self._check_ready()
            vectors = {k: getattr(problem, k) for k in _VECTORS if getattr(problem, k) is not None}
            self._conn.send(("solve", vectors, self._pending_reset))
            self._pending_reset = False
            if not wait():
                self._restart(problem)
                return failed(
                    SolverStatus.TIME_LIMIT,
                    f"killed by the toolkit's process guard after {seconds:g} s "
                    "(the library has no time limit of its own)",
                )
            kind, payload = self._conn.recv()
        except (EOFError, OSError, SolverError) as exc:
            self._restart(problem)
            why = f"worker failed: {type(exc).__name__}: {exc}"
            return failed(SolverStatus.NUMERICAL_ERROR, why)
        if kind != "ok":
            return failed(SolverStatus.NUMERICAL_ERROR, str(payload))
        return payload
