"""Wall-clock guard of QP libraries without a time limit: the solve runs in a killable worker."""

from __future__ import annotations

import atexit
import contextlib
import importlib
import os
import queue
import subprocess
import sys
import threading
import time
import weakref
from multiprocessing.connection import Connection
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
#: Least seconds before the limit at which an unfinished solve is killed, so that the whole
#: call (kill, hand-over, the toolkit's status) ends within the limit. The margin actually used
#: is :func:`kill_margin`: this floor, :data:`KILL_MARGIN_FRACTION` of the limit or 1.5 × the
#: worst kill latency measured in this process
#: (deadline → the guard's return) over the last :data:`LATENCY_WINDOW` kills, whichever is
#: larger, at most a quarter of the limit.
KILL_MARGIN = 0.02
#: Least fraction of the limit kept as the kill margin (40 ms of 0.5 s): the latency from the
#: deadline to the guard's return measured 12–44 ms at load 12 on the shared 2-core machine.
KILL_MARGIN_FRACTION = 0.08
#: Kills whose measured latency :func:`kill_margin` remembers.
LATENCY_WINDOW = 20
_latencies: list[float] = []


def kill_margin(seconds: float) -> float:
    """Seconds before a limit of ``seconds`` at which the guard kills an unfinished solve."""
    measured = 1.5 * max(_latencies, default=0.0)
    return min(max(KILL_MARGIN, KILL_MARGIN_FRACTION * seconds, measured), 0.25 * seconds)


def _record_latency(seconds: float) -> None:
    _latencies.append(seconds)
    del _latencies[:-LATENCY_WINDOW]


#: Idle workers kept imported and ready (two: a second kill in a row still finds one ready).
SPARES = 2
#: Most idle workers kept (workers of closed guards return to the pool up to this number).
MAX_POOL = 4
#: Seconds :meth:`ProcessGuard.wait_ready` waits for a new worker (imports and setup).
STARTUP_TIMEOUT = 60.0


def shipped(problem: QPProblem) -> QPProblem:
    """``problem`` as a plain :class:`QPProblem` unless its class belongs to the QP layer.

    A subclass of a higher layer (e.g. the nonlinear controller's prepared QP) would make the
    worker import its module, and that module's layer, while unpickling: 0.45–0.6 s before the
    first set-up of every new worker, measured. Classes of the QP layer (the stage-structured
    QP that HPIPM needs) are kept: the worker has that layer imported.
    """
    if type(problem).__module__.startswith("mpc_casadi.qp."):
        return problem
    plain = object.__new__(QPProblem)
    plain.__dict__.update(problem.__getstate__())
    return plain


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
    conn.send(("idle", None))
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


#: The zygote's program: the package root is registered without running its ``__init__``
#: (which imports every layer, ~1 s), so that the zygote imports only the QP layer it needs.
_ZYGOTE_CODE = """
import importlib.util, sys, types
spec = importlib.util.find_spec("mpc_casadi")
root = types.ModuleType("mpc_casadi")
root.__path__ = list(spec.submodule_search_locations)
root.__spec__ = spec
sys.modules["mpc_casadi"] = root
from mpc_casadi.qp.guard import zygote_main
zygote_main({fd})
"""


def zygote_main(fd: int) -> None:
    """The zygote: import :data:`PRELOAD` once, then fork one ready worker per request.

    A worker forked from the zygote starts in about a millisecond with every library already
    imported: a new worker (after a kill) never competes for the CPU with a solve the way a
    fresh interpreter importing casadi and proxsuite (1 s of CPU, 1–25 s of wall-clock on a
    loaded machine) did. The zygote stays single-threaded (a fork copies only the calling
    thread), reaps its children, and ends when the parent closes the control socket.
    """
    import select
    import socket

    ctl = socket.socket(fileno=fd)
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:  # an optional library that is not installed
            pass
    ctl.sendall(b"R")
    while True:
        with contextlib.suppress(ChildProcessError):
            while os.waitpid(-1, os.WNOHANG)[0]:
                pass
        if not select.select([ctl], [], [], 1.0)[0]:
            continue
        if not ctl.recv(1):  # the parent closed the socket (or exited)
            os._exit(0)  # no interpreter teardown: nothing of the zygote's needs it
        mine, theirs = socket.socketpair()
        pid = os.fork()
        if pid == 0:  # the worker
            ctl.close()
            mine.close()
            try:
                worker_main(theirs.detach())
            finally:
                os._exit(0)
        theirs.close()
        socket.send_fds(ctl, [pid.to_bytes(8, "little")], [mine.fileno()])
        mine.close()


#: Environment of the zygote and its workers: one BLAS/OpenMP thread. OpenBLAS's thread pool in
#: a forked worker made LAPACK 5-100x slower at load 14 (eigvalsh of a 330x330 P: 0.9 s against
#: 0.04 s single-threaded; the set-up of the sparse Delphin2 QP 12.5 s against 0.27 s), and a
#: bounded solve should not compete with itself for the cores.
SINGLE_THREADED = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class _Zygote:
    """The parent's handle on the zygote process (one per parent process, started lazily)."""

    def __init__(self) -> None:
        import socket

        parent, child = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        env.update(SINGLE_THREADED)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _ZYGOTE_CODE.format(fd=child.fileno())],
            pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, env=env, close_fds=True,
        )
        child.close()
        self.sock = parent
        self.ready = False
        self.lock = threading.Lock()

    def fork(self, timeout: float) -> tuple[int, int]:
        """``(pid, fd)`` of a new worker; waits (at most ``timeout`` s) for the zygote's imports."""
        import select
        import socket

        with self.lock:
            if not self.ready:
                if not select.select([self.sock], [], [], timeout)[0]:
                    raise SolverError(f"the process guard's zygote did not start in {timeout:g} s")
                if self.sock.recv(1) != b"R":
                    raise SolverError("the process guard's zygote failed to start")
                self.ready = True
            self.sock.sendall(b"F")
            msg, fds, _, _ = socket.recv_fds(self.sock, 8, 1)
            if len(msg) != 8 or len(fds) != 1:
                raise SolverError("the process guard's zygote failed to fork a worker")
            return int.from_bytes(msg, "little"), fds[0]

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=1.0)
        if self.proc.poll() is None:
            self.proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=1.0)


_zygote: _Zygote | None = None
_zygote_lock = threading.Lock()


def _get_zygote() -> _Zygote:
    global _zygote
    with _zygote_lock:
        if _zygote is None or not _zygote.alive():
            _zygote = _Zygote()
        return _zygote


def prestart(timeout: float = STARTUP_TIMEOUT) -> None:
    """Start the zygote and wait for its imports (a controller calls it at construction).

    A guard made later then gets a worker in milliseconds: the 1–25 s of the first start is
    never charged to a control step.
    """
    z = _get_zygote()
    with z.lock:
        if not z.ready and _wait_readable(z.sock, timeout):
            z.ready = z.sock.recv(1) == b"R"


def _wait_readable(sock: Any, timeout: float) -> bool:
    import select

    return bool(select.select([sock], [], [], timeout)[0])


class _Worker:
    """One worker process (forked by the zygote) and the parent's end of its socket."""

    def __init__(self) -> None:
        self.pid, fd = _get_zygote().fork(STARTUP_TIMEOUT)
        self.conn = Connection(fd)
        self.imported = False
        self.dead = False
        self._lock = threading.Lock()

    def wait_imported(self, timeout: float) -> bool:
        """Wait (at most ``timeout`` s) for the worker's "idle" message: its imports are done."""
        if self.imported:
            return True
        end = time.perf_counter() + max(timeout, 0.0)
        if not self._lock.acquire(timeout=max(timeout, 0.0)):
            return False
        try:
            if not self.imported and self.conn.poll(max(end - time.perf_counter(), 0.0)):
                kind, detail = self.conn.recv()
                if kind != "idle":
                    raise SolverError(f"the process guard's worker failed to start: {detail}")
                self.imported = True
        finally:
            self._lock.release()
        return self.imported

    def alive(self) -> bool:
        if self.dead:
            return False
        try:
            os.kill(self.pid, 0)  # a dead worker is reaped by the zygote within 1 s
        except OSError:
            self.dead = True
        return not self.dead

    def kill(self) -> None:
        """SIGKILL now (one system call: the only part of a kill on the time-critical path)."""
        if not self.dead:
            self.dead = True
            with contextlib.suppress(OSError):
                os.kill(self.pid, 9)

    def stop(self) -> None:
        """Kill the process and close the socket (the zygote reaps it)."""
        self.kill()
        with contextlib.suppress(OSError):
            self.conn.close()


# re-entrant: a guard collected by the GC inside a locked section gives its worker back here
_spare_lock = threading.RLock()
_spares: list[_Worker] = []


_fill_lock = threading.Lock()


def _fill_spares(first: _Worker | None = None) -> None:
    """Fork spares from the zygote until :data:`SPARES` are idle (each ready in milliseconds)."""
    if not _fill_lock.acquire(blocking=False):
        return  # another thread is filling the pool
    try:
        with contextlib.suppress(SolverError, OSError, EOFError):
            if first is not None:
                first.wait_imported(STARTUP_TIMEOUT)
            while True:
                with _spare_lock:
                    _spares[:] = [w for w in _spares if w.alive()]
                    if len(_spares) >= SPARES:
                        break
                    w = _Worker()
                    _spares.append(w)
                w.wait_imported(STARTUP_TIMEOUT)
    finally:
        _fill_lock.release()


def _give_back(worker: _Worker) -> None:
    """Return an idle, set-up worker to the pool (its imports are the expensive part)."""
    try:
        while worker.conn.poll(0):  # nothing should be pending; drop it if it is
            worker.conn.recv()
    except (EOFError, OSError):
        worker.stop()
        return
    with _spare_lock:
        if worker.alive() and len(_spares) < MAX_POOL:
            _spares.insert(0, worker)
            return
    worker.stop()


def _take_worker() -> _Worker:
    """An idle spare worker (already importing) or a new one; new spares start behind it.

    The spares are refilled from a thread, so that a restart after a killed solve costs the
    caller only the hand-over, not the start of a process.
    """
    with _spare_lock:
        w = None
        while _spares and w is None:
            cand = _spares.pop(0)
            w = cand if cand.alive() else None
    cold = w is None
    if w is None:
        w = _Worker()
    global _filling
    _filling = threading.Thread(target=_fill_spares, args=(w if cold else None,), daemon=True)
    _filling.start()
    return w


_filling: threading.Thread | None = None


def _wait_filled(timeout: float) -> None:
    """Wait for the spares being forked (so that their start never competes with a solve)."""
    t = _filling
    if t is not None:
        t.join(timeout)


_guards: weakref.WeakSet[ProcessGuard] = weakref.WeakSet()


@atexit.register
def _stop_all() -> None:
    """At exit: end the spares, every guard's worker and the zygote."""
    for guard in list(_guards):
        guard.close()
    with _spare_lock:
        for w in _spares:
            w.stop()
        _spares.clear()
    if _zygote is not None:
        _zygote.stop()


_jobs: queue.SimpleQueue | None = None
_jobs_lock = threading.Lock()


def _replacer() -> queue.SimpleQueue:
    """The queue of the one thread that replaces killed workers (started once, not at a kill).

    Starting a thread at each kill put ``Thread.start`` (it waits until the new thread runs)
    and the new thread's hold on the interpreter lock on the solve's critical path: 15–40 ms
    past the deadline at load 6.
    """
    global _jobs
    with _jobs_lock:
        if _jobs is None:
            _jobs = queue.SimpleQueue()
            threading.Thread(target=_replace_loop, args=(_jobs,), daemon=True).start()
        return _jobs


def _replace_loop(jobs: queue.SimpleQueue) -> None:
    while True:
        guard, old, done = jobs.get()
        time.sleep(0.002)  # let the killed solve's caller return first
        with contextlib.suppress(Exception):  # reported by the next solve ("not ready")
            guard._replace(old, done)
        done.set()


class _Slot:
    """The worker a guard currently uses (separate from the guard, for its finalizer)."""

    def __init__(self) -> None:
        self.worker: _Worker | None = None
        self.ready = False

    def release(self) -> None:
        """Give a ready worker back to the pool, end one that is still starting."""
        w, self.worker = self.worker, None
        if w is None:
            return
        if self.ready:
            _give_back(w)
        else:
            w.stop()
        self.ready = False


class ProcessGuard:
    """Runs one backend's solves in a worker process and kills it when a solve overruns.

    The worker holds its own instance of the backend (same class, problem and settings), gets
    the current vectors with each solve request and sends back the raw, unverified answer; the
    caller verifies it. When no answer arrives :func:`kill_margin` before the limit, the worker
    is killed (the library cannot be interrupted from inside), the solve returns ``TIME_LIMIT``
    and a new worker (an idle one of the pool, forked from the zygote with every library
    imported) is set up on the guard's first data by the one replacer thread, so the next solve
    finds it ready. :meth:`rebuild` moves the guard's worker to a new problem (the nonlinear
    controller's QP of each step): no process is started per step. A worker that dies (a crash
    of the library) gives ``NUMERICAL_ERROR`` and is replaced the same way. A closed (or
    collected) guard gives its worker back to the pool.
    """

    def __init__(self, spec: tuple[str, str, Any], problem: QPProblem, settings: Any) -> None:
        self.spec = spec
        self.settings = settings
        self.restarts = 0
        self._pending_reset = False
        self._slot = _Slot()
        self._starting: threading.Event | None = None
        # a new worker is always set up on this (the data the guard was made with): the data
        # of the solve that had to be killed may be what stalls the library, even in its setup;
        # every solve sends its own vectors anyway
        self._template = problem
        self._finalizer = weakref.finalize(self, _Slot.release, self._slot)
        _replacer()  # started now, so that a kill never starts a thread
        self._start(problem)
        _guards.add(self)

    def _start(self, problem: QPProblem) -> None:
        w = _take_worker()
        w.conn.send(("setup", self.spec, shipped(problem), self.settings))
        self._slot.worker, self._slot.ready = w, False

    def wait_ready(self, timeout: float = STARTUP_TIMEOUT) -> None:
        """Block until the worker has built its workspace and the pool's spares are forked."""
        self._join_start(timeout)
        _wait_filled(timeout)
        w = self._slot.worker
        if (
            not self._slot.ready and w is not None and w.wait_imported(timeout)
            and w.conn.poll(timeout)
        ):
            self._check_ready()

    def _join_start(self, timeout: float) -> bool:
        if self._starting is not None:
            if not self._starting.wait(timeout):
                return False
            self._starting = None
        return True

    def _check_ready(self) -> None:
        w = self._slot.worker
        assert w is not None
        kind, detail = w.conn.recv()
        if kind != "ready":
            raise SolverError(f"the process guard's worker could not set up the backend: {detail}")
        self._slot.ready = True

    def rebuild(self, problem: QPProblem) -> None:
        """Set the worker up on a new problem (same backend class and settings).

        The request is sent to the running worker (no new process); a worker still being
        replaced gets it when ready. Like a new guard it waits for the set-up (the caller has
        just set the same backend up in its own process: the set-up is not part of a solve's
        budget, in the worker or not).
        """
        self._join_start(STARTUP_TIMEOUT)
        self._template = problem
        self._pending_reset = False
        w = self._slot.worker
        if w is None:
            self._start(problem)
            self.wait_ready()
            return
        try:
            if not self._slot.ready:  # drain the pending "ready" of the previous set-up first
                if w.wait_imported(STARTUP_TIMEOUT) and w.conn.poll(STARTUP_TIMEOUT):
                    w.conn.recv()
            w.conn.send(("setup", self.spec, shipped(problem), self.settings))
            self._slot.ready = False
        except (EOFError, OSError, SolverError):  # a dead worker: a new one on this problem
            w.stop()
            self._start(problem)
        self.wait_ready()

    def close(self) -> None:
        """Give the worker back to the pool (or end it if it is not ready)."""
        self._join_start(STARTUP_TIMEOUT)
        self._finalizer()

    def request_reset(self) -> None:
        """Make the next solve start cold (forwarded to the worker's ``reset_warm_start``)."""
        self._pending_reset = True

    def _restart(self) -> None:
        """Kill the worker now; hand over to a new one from a thread (off the caller's time)."""
        w, self._slot.worker, self._slot.ready = self._slot.worker, None, False
        if w is not None:
            w.kill()  # the socket is closed by the thread, off the time-critical path
        self.restarts += 1
        self._pending_reset = False
        done = self._starting = threading.Event()
        _replacer().put((self, w, done))

    def _replace(self, old: _Worker | None, done: threading.Event) -> None:
        try:
            if old is not None:
                old.stop()
            self._start(self._template)
        finally:
            done.set()

    def solve(
        self, problem: QPProblem, seconds: float, name: str, t0: float | None = None
    ) -> QPSolution:
        """Solve ``problem`` (its current vectors) in the worker within ``seconds`` of ``t0``.

        ``t0`` (default: now) is the :func:`time.perf_counter` at which the caller's solve
        began. A solve issued while a new worker is still being set up waits for it within the
        budget; when it is not ready in time the answer is ``TIME_LIMIT`` with
        ``info["guard_not_ready"]`` (no solve was sent: the data did not overrun anything).
        """
        t0 = time.perf_counter() if t0 is None else t0
        n = problem.n
        deadline = t0 + seconds - kill_margin(seconds)

        def left() -> float:
            return max(deadline - time.perf_counter(), 0.0)

        def failed(status: SolverStatus, why: str, **info: Any) -> QPSolution:
            return QPSolution(
                x=np.full(n, np.nan), status=status, backend=name, native_status=why,
                info={"guard_restarts": self.restarts, **info},
            )

        not_ready = failed(
            SolverStatus.TIME_LIMIT, f"guard worker not ready within {seconds:g} s",
            guard_not_ready=True,
        )
        try:
            if not self._join_start(left()) or self._slot.worker is None:
                return not_ready
            conn = self._slot.worker.conn
            if not self._slot.ready:
                # still starting: no solve was sent, nothing to kill
                if not self._slot.worker.wait_imported(left()) or not conn.poll(left()):
                    return not_ready
                self._check_ready()
                if left() < 0.5 * seconds:  # ready now, too late to risk a kill: next solve
                    return not_ready
            vectors = {k: getattr(problem, k) for k in _VECTORS if getattr(problem, k) is not None}
            conn.send(("solve", vectors, self._pending_reset))
            self._pending_reset = False
            if not conn.poll(left()):
                self._restart()
                _record_latency(time.perf_counter() - deadline)
                return failed(
                    SolverStatus.TIME_LIMIT,
                    f"killed by the toolkit's process guard after {seconds:g} s "
                    "(the library has no time limit of its own)",
                )
            kind, payload = conn.recv()
        except (EOFError, OSError, SolverError) as exc:
            self._restart()
            why = f"worker failed: {type(exc).__name__}: {exc}"
            return failed(SolverStatus.NUMERICAL_ERROR, why)
        if kind != "ok":
            return failed(SolverStatus.NUMERICAL_ERROR, str(payload))
        return payload
