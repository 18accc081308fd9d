"""The generated C step run behind ``make_step``, with the Python controller's log and counters."""

from __future__ import annotations

import ctypes
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.codegen.build import build_shared
from mpc_casadi.codegen.compiled import CompiledController
from mpc_casadi.codegen.generator import generate
from mpc_casadi.codegen.nmpc_runtime import CompiledNMPC, compile_nmpc
from mpc_casadi.core.errors import (
    CodegenError,
    ConcurrentUseError,
    DimensionError,
    ValidationError,
)
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import to_float_array
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.nmpc.controller import NMPCController
from mpc_casadi.shell.fallback import STEP_SOURCES
from mpc_casadi.shell.records import DEFAULT_LOG_SIZE, StepCounters, StepRecord
from mpc_casadi.shell.stuck import StuckSensorDetector

RUNTIME_FLAGS = ("-O3",)
"""Added to the compile of the run time's library: -O3 unrolls and pairs the independent sums
(the 256-row DAQP step: 15 % faster than -O2, measured); it changes no floating-point result
(no fast-math, no contraction into FMA on the host's baseline instruction set)."""
_STATUSES = list(SolverStatus)
_BUDGET = (SolverStatus.MAX_ITER, SolverStatus.TIME_LIMIT)
#: Return codes of ``<prefix>_step`` (api.h.in).
_FLAG_INVALID_MEASUREMENT, _FLAG_INVALID_SETPOINT, _ERR_INVALID_INPUT = 1, 2, -2


class CompiledRuntime:
    """An :class:`~mpc_casadi.linear.controller.MPCController` whose step runs as generated C code.

    Built by :meth:`MPCController.compile`: the controller is generated (double precision; the
    Hildreth variant for a Hildreth-backed controller — with ``HildrethSettings.finish`` the C
    step finishes on the detected active set as the Python backend does — and the DAQP variant,
    DAQP's vendored C with static workspaces, for a controller on the native ``daqp``
    backend), compiled into a shared library in a temporary folder, and loaded once.
    :meth:`make_step` then copies ``y`` and ``r`` into buffers bound at build time, makes one C
    call, and keeps the same :attr:`log` (:class:`StepRecord`) and :attr:`counters`
    (:class:`StepCounters`) as the Python controller; the numbers agree with the Python step to
    rounding (the same operations in the same order). ``solve_time`` in a record is the time of
    the whole C step (the C code does not time its QP separately).

    Parameters
    ----------
    controller
        The controller to compile (its formulation, backend settings, observer, fallback).
    record
        As for :class:`MPCController` (default: the controller's log size).
    work_dir
        Where the bundle and library are built (default: a temporary folder removed with this
        object).
    cc
        Host C compiler.

    Raises
    ------
    CodegenError
        When the controller uses a feature the generated step lacks (another backend, the
        sparse formulation, a Hildreth ``time_limit``, …) or the build fails.

    """

    def __init__(
        self,
        controller: MPCController,
        *,
        record: bool | int | None = None,
        work_dir: str | Path | None = None,
        cc: str = "gcc",
    ) -> None:
        if not isinstance(controller, MPCController):
            raise ValidationError(
                f"controller must be an MPCController, got {type(controller).__name__}"
            )
        self._tmp = None
        if work_dir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="mpc_casadi_runtime_")
            work_dir = self._tmp.name
        work = Path(work_dir)
        self.result = generate(controller, work / "bundle", prefix="mpcrt", precision="double",
                               variant=runtime_variant(controller))
        lib = build_shared(self.result, cc=cc, extra_flags=RUNTIME_FLAGS)
        self.compiled = CompiledController(self.result, lib)
        self.controller = controller
        self.nu, self.ny, self.nx = controller.nu, controller.ny, self.compiled.nx
        self._raise = controller.fallback.on_invalid_input == "raise"
        scr = controller.screening
        self._y_lo, self._y_hi = scr.output_min, scr.output_max
        self._stuck = StuckSensorDetector(
            controller.ny, controller.fallback.stuck_after, controller.constraints.u_max
        )
        self._bind()
        self._lock = threading.Lock()
        if record is None:
            self._log_size = controller._log_size
        elif isinstance(record, bool):
            self._log_size = DEFAULT_LOG_SIZE if record else 0
        else:
            from mpc_casadi.core.validation import positive_int

            self._log_size = positive_int(record, "record")
        self.record = self._log_size > 0
        self.reset()

    def _bind(self) -> None:
        """Pointers and numpy views of the C workspace, fixed for the object's lifetime."""
        c = self.compiled
        lib, p, ws = c._lib, self.result.prefix, ctypes.byref(c._ws)
        dbl = ctypes.POINTER(ctypes.c_double)

        def view(name: str, ctype: Any, size: int) -> np.ndarray:
            fn = getattr(lib, f"{p}_{name}")
            fn.argtypes = [ctypes.c_void_p]
            fn.restype = ctypes.POINTER(ctype)
            return np.ctypeslib.as_array(fn(ws), shape=(size,))

        try:
            self._x_step = view("step_estimate", ctypes.c_double, self.nx)
            self._plan = view("planned_moves", ctypes.c_double, self.nu)
            self._residual = view("residual", ctypes.c_double, 1)
            self._info = view("step_info", ctypes.c_int, 3)
            self._counts = view("counts", ctypes.c_long, 7)
        except AttributeError as exc:
            raise CodegenError(f"the compiled bundle lacks an accessor: {exc}") from exc
        self._y = np.zeros(self.ny)
        self._r = np.zeros(self.ny)
        self._u_out = np.zeros(self.nu)
        step = getattr(lib, f"{p}_step")
        step.argtypes = [ctypes.c_void_p, dbl, dbl, dbl]
        step.restype = ctypes.c_int
        self._step = step
        self._args = (
            ctypes.c_void_p(ctypes.addressof(c._ws)),
            self._y.ctypes.data_as(dbl),
            self._r.ctypes.data_as(dbl),
            self._u_out.ctypes.data_as(dbl),
        )

    # -- the MPCController interface ------------------------------------------------------------
    @property
    def u(self) -> np.ndarray:
        """The input applied at the last step."""
        return self._u.copy()

    @property
    def initial_input(self) -> np.ndarray:
        """The input the controller starts from (and returns to on :meth:`reset`)."""
        return self.controller.initial_input

    @property
    def constraints(self) -> Any:
        """The hard input limits the generated step clamps to (the Python controller's)."""
        return self.controller.constraints

    def reset(self, u0: Any = None, x_hat: Any = None) -> None:
        """Restart: input back to the initial one; observer, plan, log and counters cleared.

        Raises
        ------
        CodegenError
            For ``u0`` or ``x_hat``: the generated reset restarts from the generated values only.

        """
        if u0 is not None or x_hat is not None:
            raise CodegenError(
                "the compiled step resets to its generated initial input and an uninitialised "
                "observer only; reset(u0=..., x_hat=...) needs the Python controller"
            )
        self.compiled.reset()
        self._u = self.controller.initial_input
        self.log: list[StepRecord] = []
        self.counters = StepCounters()
        self.last_error = ""
        self._stuck.reset()

    def _load(self, value: Any, name: str, buf: np.ndarray) -> None:
        if type(value) is np.ndarray and value.shape == buf.shape and value.dtype.kind in "fiu":
            np.copyto(buf, value)
            return
        # complex, text or objects whose __float__ raises: ValidationError naming the value
        arr = to_float_array(value, name).reshape(-1)
        if arr.shape[0] != self.ny:
            raise DimensionError(f"{name} must be a vector of length {self.ny}, got {arr.shape}")
        buf[:] = arr

    def make_step(self, y: Any, r: Any) -> np.ndarray:
        """One control step in C: measured outputs ``y`` and set-point ``r`` in, input out.

        One thread at a time, as the Python controller: a call while another thread steps
        raises :class:`~mpc_casadi.ConcurrentUseError`.

        Raises
        ------
        DimensionError
            When ``y`` or ``r`` has the wrong length.
        ValidationError
            For NaN/inf input with ``on_invalid_input="raise"`` (nothing changes).

        """
        if not self._lock.acquire(blocking=False):
            raise ConcurrentUseError(
                "this CompiledRuntime is stepping in another thread; build one per thread"
            )
        try:
            return self._step_locked(y, r)
        finally:
            self._lock.release()

    def _step_locked(self, y: Any, r: Any) -> np.ndarray:
        t0 = time.perf_counter()
        self._load(y, "y", self._y)
        self._load(r, "r", self._r)
        t1 = time.perf_counter()
        rc = self._step(*self._args)
        t2 = time.perf_counter()
        if rc < 0:
            if rc == _ERR_INVALID_INPUT:
                raise ValidationError(
                    "y or r contains NaN or infinite entries (or values outside the "
                    f"plausibility ranges): y={self._y.tolist()}, "
                    f"r={self._r.tolist()}"
                )
            raise CodegenError(f"{self.result.prefix}_step returned error code {rc}")
        u_prev = self._u
        u = self._u_out.copy()  # never modified in place: shared by the record and self._u
        self._u = u
        stuck = False
        if self._stuck.after:  # the shell's detector (flag only: the C step does not skip)
            y = self._y
            valid = bool(np.all((y >= self._y_lo) & (y <= self._y_hi)))
            stuck = self._stuck.update(y if valid else None)
            self._stuck.input_moved(u - u_prev, u)
            self.counters.stuck_sensor += stuck
        st_code, iters, src_code = self._info.tolist()
        status = _STATUSES[st_code]
        source = STEP_SOURCES[src_code]
        c = self.counters
        setattr(c, source, getattr(c, source) + 1)
        c.statuses[status.value] = c.statuses.get(status.value, 0) + 1
        y_ok = not rc & _FLAG_INVALID_MEASUREMENT
        r_ok = not rc & _FLAG_INVALID_SETPOINT
        if rc:
            c.invalid_measurement += not y_ok
            c.invalid_setpoint += not r_ok
            c.reacquired = int(self._counts[6])
        elif self._counts[6] != c.reacquired:
            c.reacquired = int(self._counts[6])
        if self.record:
            solved = status is not SolverStatus.INVALID_INPUT or iters > 0
            self.log.append(
                StepRecord(
                    u=u,
                    du_applied=u - u_prev,
                    du_solver=self._plan.copy(),
                    x_hat=self._x_step.copy(),
                    status=status,
                    iterations=iters,
                    source=source,
                    solve_time=t2 - t1,
                    step_time=time.perf_counter() - t0,
                    primal_residual=float(self._residual[0]) if solved else float("nan"),
                    measurement_ok=y_ok,
                    setpoint_ok=r_ok,
                    budget_overrun=status in _BUDGET,
                    stuck_sensor=stuck,
                )
            )
            if len(self.log) > 2 * self._log_size:
                del self.log[: -self._log_size]
        return u.copy()


def runtime_variant(controller: MPCController) -> str:
    """The code-generation variant that reproduces ``controller``'s backend: "daqp" or "hildreth".

    Raises
    ------
    CodegenError
        For a DAQP-backed controller on another than the condensed formulation (the variant
        solves the condensed QP; the Python backend would solve the sparse one).

    """
    from mpc_casadi.linear.formulation import CondensedFormulation
    from mpc_casadi.qp.solvers.daqp_ import DaqpBackend

    if not isinstance(controller.backend, DaqpBackend):
        return "hildreth"
    if not isinstance(controller.formulation, CondensedFormulation):
        raise CodegenError(
            "the compiled DAQP step solves the condensed QP: build the controller with "
            f"MPCSettings.formulation='condensed' (got {controller.formulation.kind!r})"
        )
    return "daqp"


def compile_controller(controller: Any, **kwargs: Any) -> CompiledRuntime | CompiledNMPC:
    """Return ``controller`` as generated C behind the same ``make_step``, log and counters.

    Parameters
    ----------
    controller
        A linear :class:`~mpc_casadi.MPCController` (condensed formulation; the Hildreth backend
        with any settings but a ``time_limit``, or the native ``daqp`` backend without one), or
        an :class:`~mpc_casadi.nmpc.NMPCController` (handed to
        :func:`~mpc_casadi.codegen.nmpc_runtime.compile_nmpc`: the RTI step in C).
    **kwargs
        Passed on to :class:`CompiledRuntime` (``record``, ``work_dir``, ``cc``) or to
        :func:`~mpc_casadi.codegen.nmpc_runtime.compile_nmpc` (``record``, ``work_dir``, ``cc``,
        ``opt``, ``expand``).

    Returns
    -------
    CompiledRuntime or CompiledNMPC
        The compiled controller.

    Raises
    ------
    CodegenError
        When the controller uses a feature the generated step lacks, or the build fails.

    """
    if isinstance(controller, NMPCController):
        return compile_nmpc(controller, **kwargs)
    return CompiledRuntime(controller, **kwargs)
