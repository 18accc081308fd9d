"""The generated C NMPC step behind ``make_step`` (ctypes), with the shell's log and counters."""

from __future__ import annotations

import ctypes
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.codegen.nmpc_generator import NMPCBundle, check_nmpc_scope, generate_nmpc
from mpc_casadi.core.errors import CodegenError, ConcurrentUseError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import positive_int
from mpc_casadi.qp.solvers.qpsolvers_ import DAQP_STATUS_MAP
from mpc_casadi.shell.records import DEFAULT_LOG_SIZE, StepCounters
from mpc_casadi.shell.stuck import StuckSensorDetector

#: Flags of the run time's library: no fast-math, no FMA contraction (results as the source says).
NMPC_FLAGS = ("-std=c99", "-O3", "-ffp-contract=off")
#: The optimisation flag of :data:`NMPC_FLAGS` (``compile_nmpc(..., opt="-O1")`` builds faster).
DEFAULT_OPT = "-O3"
#: The C step's sources (``info[0]``), the names of the shell's fallback ladder.
SOURCES = ("qp", "shifted_plan", "hold")
_BUDGET = (SolverStatus.MAX_ITER, SolverStatus.TIME_LIMIT)
#: Entries of the C step's info array (``NMPC_INFO_SIZE`` in ``nmpc_step.h``).
INFO_SIZE = 9
#: The trajectory guess a step's QP was built on (``info[7]``, ``NMPC_GUESS_*``; -1: none).
GUESSES = ("shifted", "half", "quarter", "hold", "constant", "anchor", "estimate")


def build_nmpc(bundle: NMPCBundle, out: Path, *, cc: str = "gcc", shared: bool = True,
               extra_sources: tuple[Path, ...] = (), extra_flags: tuple[str, ...] = (),
               opt: str = DEFAULT_OPT) -> Path:
    """Compile the bundle (a shared library, or an executable with ``extra_sources``' main)."""
    flags = [opt if f == DEFAULT_OPT else f for f in NMPC_FLAGS]
    cmd = [cc, *flags, *bundle.cflags, *extra_flags, "-I", str(bundle.folder), "-I",
           str(bundle.folder / "daqp")]
    if shared:
        cmd += ["-fPIC", "-shared"]
    cmd += [*map(str, bundle.sources), *map(str, extra_sources), "-o", str(out), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
    if proc.returncode != 0:
        raise CodegenError(f"compiling the NMPC step failed:\n{proc.stderr[-4000:]}")
    return out


def qp_status(solved: bool, exitflag: int, native: bool = False) -> SolverStatus:
    """The step's :class:`SolverStatus` from the C step's DAQP exit flag, as Python records it.

    ``solved``: a set-point was available, so the step tried a QP (else INVALID_INPUT, as the
    shell records a step without a solve). Exit flag 0 (the QP data were not finite after a
    re-seed: no solve) is NUMERICAL_ERROR, as the Python step's failed build. ``native``: the
    controller's backend is ``"daqp"`` (its exit-flag map,
    :data:`mpc_casadi.qp.solvers.daqp_.STATUS_MAP`), else ``"qpsolvers:daqp"``'s. DAQP's
    NONCONVEX becomes NUMERICAL_ERROR, as :meth:`QPBackend.solve` does when the toolkit's own
    convexity check passed (the RTI's Gauss-Newton Hessian is positive semi-definite).
    """
    if not solved:
        return SolverStatus.INVALID_INPUT
    table = DAQP_STATUS_MAP
    if native:  # the native backend (daqp installed: the controller was built with it)
        from mpc_casadi.qp.solvers import daqp_

        table = daqp_.STATUS_MAP
    status = table.get(int(exitflag), SolverStatus.NUMERICAL_ERROR)
    return SolverStatus.NUMERICAL_ERROR if status is SolverStatus.NONCONVEX else status


class CompiledNMPC:
    """An :class:`~mpc_casadi.nmpc.NMPCController`'s RTI step run as generated C code.

    Built by :func:`compile_nmpc` (or :func:`~mpc_casadi.codegen.compile_controller`).
    :meth:`make_step` screens ``y`` and ``r`` with the controller's own screens (shape, NaN/inf,
    plausibility and set-point ranges, the set-point clip), makes one C call (preparation,
    estimator, QP, acceptance, fallback, clamp) and keeps the same :attr:`log` and
    :attr:`counters` (:class:`~mpc_casadi.StepCounters`) as the Python controller. Records are
    :class:`~mpc_casadi.nmpc.controller.NMPCStepRecord`: ``solve_time`` is the whole C call
    (it prepares and solves; the C code times neither phase), ``prep_time`` and ``step_norm``
    are NaN (not measured in C), ``feedback_time`` is measurement in → input out,
    ``budget_overrun`` is MAX_ITER or TIME_LIMIT. A stuck sensor (``stuck_after``) is flagged
    and counted by the shell's detector in Python, as the linear run time does.

    :attr:`last_info` describes the last step as the C step reports it: ``source``,
    ``daqp_exitflag``, ``iterations``, ``primal_residual``, ``reseeds`` (so far),
    ``accepted``, ``gate`` (0 pass, 1 rejected, 2 re-acquired, 3 waiting for ``init_samples``
    agreeing samples), ``guess`` (the trajectory guess the QP was built on, one of
    :data:`GUESSES`, None: none) and ``initialized``.

    The C step starts from the controller's state when compiled (it must not have stepped);
    :meth:`reset` returns to that state. One thread at a time: a call while another thread
    steps raises :class:`~mpc_casadi.ConcurrentUseError`.
    """

    def __init__(self, ctrl: Any, work_dir: str | Path | None = None, cc: str = "gcc",
                 opt: str = DEFAULT_OPT, expand: bool = False,
                 precision: str = "double", *,
                 record: bool | int | None = None) -> None:
        check_nmpc_scope(ctrl)
        if ctrl._pending is not None or ctrl.log:
            raise CodegenError("compile the NMPC controller before its first step (or reset it)")
        self._tmp = None
        if work_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="mpcg_nmpc_")
            work_dir = self._tmp.name
        self.folder = Path(work_dir)
        self.bundle = generate_nmpc(ctrl, self.folder, expand, precision)
        self.library = build_nmpc(self.bundle, self.folder / "libnmpc.so", cc=cc, opt=opt)
        self._lib = ctypes.CDLL(str(self.library))
        d = self.bundle.dims
        self._dims = d
        self.controller = ctrl
        self._native = ctrl.backend_name == "daqp"
        self.nu, self.ny = int(d["NU"]), int(d["NY"])
        self._nx = int(ctrl.model.nx)
        dp = ctypes.POINTER(ctypes.c_double)
        self._lib.nmpc_step.argtypes = [dp, ctypes.c_int, dp, ctypes.c_int, dp, dp]
        self._lib.nmpc_step.restype = ctypes.c_int
        self._lib.nmpc_init.argtypes = [dp, dp, dp, dp]
        self._lib.nmpc_state.argtypes = [dp, dp, dp]
        Z, U = ctrl.trajectory
        # the initial state, copied now: reset() returns here whatever the controller does later
        self._init = tuple(np.array(a, dtype=float, order="C")
                           for a in (ctrl.estimator.z_hat, ctrl.u, Z, U))
        self._y = np.zeros(max(1, d["NMEAS"]))
        self._r = np.zeros(d["NY"])
        self._u_out = np.zeros(d["NU"])
        self._info = np.zeros(INFO_SIZE)
        self._z = np.zeros(d["NZ"])
        self._Zs = np.zeros((d["N"] + 1, d["NZ"]))
        self._Us = np.zeros((d["NC"], d["NU"]))
        self._ptr = [a.ctypes.data_as(dp) for a in (self._y, self._r, self._u_out, self._info)]
        self._state_ptr = [a.ctypes.data_as(dp) for a in (self._z, self._Zs, self._Us)]
        self._y_screen, self._r_screen = ctrl._y_screen, ctrl._r_screen
        self._clip = bool(ctrl._clip_setpoint)
        self._r_min, self._r_max = ctrl._r_min, ctrl._r_max
        self._stuck = StuckSensorDetector(
            self._y_screen.size, ctrl.fallback.stuck_after, ctrl.constraints.u_max
        )
        if record is None:
            self._log_size = ctrl._log_size
        elif isinstance(record, bool):
            self._log_size = DEFAULT_LOG_SIZE if record else 0
        else:
            self._log_size = positive_int(record, "record")
        self.record = self._log_size > 0
        self._lock = threading.Lock()
        self.reset()

    # -- the controller interface ---------------------------------------------------------------
    @property
    def u(self) -> np.ndarray:
        """The input applied at the last step."""
        return self._u.copy()

    @property
    def initial_input(self) -> np.ndarray:
        """The input the controller starts from (and returns to on :meth:`reset`)."""
        return self._init[1].copy()

    @property
    def constraints(self) -> Any:
        """The hard input limits the generated step clamps to (the Python controller's)."""
        return self.controller.constraints

    def reset(self, u0: Any = None, x0: Any = None) -> None:
        """Back to the initial state (estimate, input, trajectory guess); log and counters cleared.

        Raises
        ------
        CodegenError
            For ``u0`` or ``x0``: the compiled step restarts from the state it was compiled
            from only (as the linear compiled run time); use the Python controller for others.

        """
        if u0 is not None or x0 is not None:
            raise CodegenError(
                "the compiled NMPC step resets to the state it was compiled from only; "
                "reset(u0=..., x0=...) needs the Python controller"
            )
        if not self._lock.acquire(blocking=False):
            raise ConcurrentUseError("this CompiledNMPC is stepping in another thread")
        try:
            dp = ctypes.POINTER(ctypes.c_double)
            self._lib.nmpc_init(*(a.ctypes.data_as(dp) for a in self._init))
            self._u = self._init[1].copy()
            self._r_last: np.ndarray | None = None
            self._plan: np.ndarray | None = None  # the C step's plan (rows: inputs)
            self._stuck.reset()
            self.log: list[Any] = []
            self.counters = StepCounters()
            self.last_error = ""
            self.last_info: dict[str, Any] = {}
        finally:
            self._lock.release()

    def make_step(self, y: Any, r: Any) -> np.ndarray:
        """One control step in C: measurement ``y`` and set-point ``r`` in, applied input out.

        Returns
        -------
        ndarray
            The input to apply now, inside the amplitude and rate limits.

        Raises
        ------
        DimensionError
            When ``y`` or ``r`` has the wrong length (nothing changes).
        ValidationError
            For complex, text or otherwise non-numeric ``y``/``r``, and for NaN/inf or
            implausible values with ``on_invalid_input="raise"`` (nothing changes).
        ConcurrentUseError
            When another thread is stepping this object.

        """
        if not self._lock.acquire(blocking=False):
            raise ConcurrentUseError(
                "this CompiledNMPC is stepping in another thread; build one per thread"
            )
        try:
            return self._step_locked(y, r)
        finally:
            self._lock.release()

    def _step_locked(self, y: Any, r: Any) -> np.ndarray:
        t0 = time.perf_counter()
        y_arr, y_ok = self._y_screen.check(y)  # both screened before anything changes
        r_arr, r_ok = self._r_screen.check(r)
        c = self.counters
        stuck = False
        if self._stuck.after:  # flag only (the C step does not skip a stuck sensor)
            stuck = self._stuck.update(y_arr if y_ok else None)
            c.stuck_sensor += stuck
        if not y_ok:
            c.invalid_measurement += 1
        if not r_ok:
            c.invalid_setpoint += 1
            r_arr = self._r_last
        elif self._clip:
            r_arr = np.minimum(np.maximum(r_arr, self._r_min), self._r_max)
        solve = r_arr is not None
        if solve:
            self._r[:] = r_arr
        if y_ok:
            self._y[: y_arr.shape[0]] = y_arr
        py, pr, pu, pi = self._ptr
        t1 = time.perf_counter()
        self._lib.nmpc_step(py, int(bool(y_ok)), pr, int(solve), pu, pi)
        t2 = time.perf_counter()
        info = self._info
        source = SOURCES[int(info[0])]
        flag = int(info[1])
        # before initialisation (init_samples agreeing samples) the C step does not solve
        solved = solve and bool(info[8])
        if solved:
            self._r_last = np.array(r_arr, dtype=float)
        status = qp_status(solved, flag, self._native)
        u_prev = self._u
        u = self._u_out.copy()  # never modified in place: shared by the record and self._u
        self._u = u
        du_applied = u - u_prev
        if self._stuck.after:
            self._stuck.input_moved(du_applied, u)
        setattr(c, source, getattr(c, source) + 1)
        c.statuses[status.value] = c.statuses.get(status.value, 0) + 1
        self.last_info = {"source": source, "daqp_exitflag": flag, "iterations": int(info[2]),
                          "primal_residual": float(info[3]), "reseeds": int(info[4]),
                          "accepted": bool(info[5]), "gate": int(info[6]),
                          "guess": GUESSES[int(info[7])] if info[7] >= 0 else None,
                          "initialized": bool(info[8])}
        gate = int(info[6])  # the C gate's verdict: 1 rejected, 2 re-acquired, 3 waiting
        if gate in (1, 3):  # a gated sample is an invalid measurement, as in Python
            c.invalid_measurement += 1
            y_ok = False  # and recorded as one (the shell's y_ok after its gate)
        elif gate == 2:
            c.reacquired += 1
        if self.record:
            self._append_record(u, u_prev, du_applied, status, source, y_ok, r_ok, stuck,
                                flag, t0, t1, t2)
        return u.copy()

    def _append_record(self, u: np.ndarray, u_prev: np.ndarray, du_applied: np.ndarray,
                       status: SolverStatus, source: str, y_ok: bool, r_ok: bool, stuck: bool,
                       flag: int, t0: float, t1: float, t2: float) -> None:
        from mpc_casadi.nmpc.controller import NMPCStepRecord

        self._lib.nmpc_state(*self._state_ptr)
        # the plan as the C step keeps it: the new U on an accepted answer, else shifted
        if source == "qp":
            self._plan = self._Us.copy()
        elif source == "shifted_plan" and self._plan is not None:
            self._plan = self._plan[1:]
        else:
            self._plan = None
        du_plan = self._plan[0] - u_prev if self._plan is not None else np.zeros(self.nu)
        nx, info = self._nx, self._info
        now = time.perf_counter()
        self.log.append(NMPCStepRecord(
            u=u, du_applied=du_applied, du_solver=du_plan, x_hat=self._z[:nx].copy(),
            status=status, iterations=int(info[2]), source=source, solve_time=t2 - t1,
            step_time=now - t0, primal_residual=float(info[3]), measurement_ok=y_ok,
            setpoint_ok=r_ok, budget_overrun=status in _BUDGET, stuck_sensor=stuck,
            prep_time=float("nan"), feedback_time=now - t0, sqp_iterations=int(flag != 0),
            d_hat=self._z[nx:].copy(), converged=False, step_norm=float("nan"),
        ))
        if len(self.log) > 2 * self._log_size:  # amortised trim: keep the newest records
            del self.log[: -self._log_size]

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The C step's estimate ``z_hat`` and trajectory guess ``(Z, U)``."""
        self._lib.nmpc_state(*self._state_ptr)
        return self._z.copy(), self._Zs.copy(), self._Us.copy()


def compile_nmpc(ctrl: Any, work_dir: str | Path | None = None, cc: str = "gcc",
                 opt: str = DEFAULT_OPT, expand: bool = False,
                 precision: str = "double", *,
                 record: bool | int | None = None) -> CompiledNMPC:
    """Generate, compile (gcc) and load ``ctrl``'s RTI step as C; see :class:`CompiledNMPC`.

    Parameters
    ----------
    ctrl
        An :class:`~mpc_casadi.nmpc.NMPCController` inside
        :data:`mpc_casadi.codegen.nmpc_generator.SCOPE`, not stepped yet.
    work_dir
        Where the bundle and library are built (default: a temporary folder removed with the
        returned object).
    cc
        Host C compiler.
    opt
        gcc's optimisation flag (no fast-math and no FMA contraction at any level, so the
        numbers do not depend on it).
    expand
        The condensed QP as one SX graph (see
        :func:`~mpc_casadi.codegen.nmpc_generator.generate_nmpc`; gcc -O3 then takes ~80 s).
    precision
        ``"double"`` or ``"float"`` (the step's real type, see ``generate_nmpc``).
    record
        Records kept in :attr:`CompiledNMPC.log` (default: the controller's log size).

    Returns
    -------
    CompiledNMPC
        The compiled controller.

    Raises
    ------
    CodegenError
        For a controller outside the scope, a stepped controller, or a failed build.

    """
    return CompiledNMPC(ctrl, work_dir, cc, opt, expand, precision, record=record)


__all__ = ["DEFAULT_OPT", "GUESSES", "INFO_SIZE", "NMPC_FLAGS", "SOURCES", "CompiledNMPC",
           "build_nmpc", "compile_nmpc", "qp_status"]
