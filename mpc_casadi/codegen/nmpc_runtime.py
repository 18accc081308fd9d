"""The generated C NMPC step run behind ``make_step`` (ctypes), with step counters."""

from __future__ import annotations

import ctypes
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.codegen.nmpc_generator import NMPCBundle, check_nmpc_scope, generate_nmpc
from mpc_casadi.core.errors import CodegenError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.solvers.qpsolvers_ import DAQP_STATUS_MAP

#: Flags of the run time's library: no fast-math, no FMA contraction (results as the source says).
NMPC_FLAGS = ("-std=c99", "-O3", "-ffp-contract=off")
#: The optimisation flag of :data:`NMPC_FLAGS` (``compile_nmpc(..., opt="-O1")`` builds faster).
DEFAULT_OPT = "-O3"
SOURCES = ("qp", "shifted_plan", "hold")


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


class CompiledNMPC:
    """An :class:`~mpc_casadi.nmpc.NMPCController`'s RTI step run as generated C code.

    Built by :func:`compile_nmpc`. :meth:`make_step` screens ``y`` and ``r`` as the Python
    shell does (its plausibility ranges and set-point range), makes one C call (preparation,
    estimator, QP, acceptance, fallback, clamp) and counts the step sources and QP statuses in
    :attr:`counters`. The C step starts from the controller's state after ``reset()``.
    """

    def __init__(self, ctrl: Any, work_dir: str | Path | None = None, cc: str = "gcc",
                 opt: str = DEFAULT_OPT, expand: bool = False,
                 precision: str = "double") -> None:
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
        self._ctrl = ctrl
        dp = ctypes.POINTER(ctypes.c_double)
        self._lib.nmpc_step.argtypes = [dp, ctypes.c_int, dp, ctypes.c_int, dp, dp]
        self._lib.nmpc_init.argtypes = [dp, dp, dp, dp]
        self._lib.nmpc_state.argtypes = [dp, dp, dp]
        self._y = np.zeros(max(1, d["NMEAS"]))
        self._r = np.zeros(d["NY"])
        self._u = np.zeros(d["NU"])
        self._info = np.zeros(7)
        self._ptr = [a.ctypes.data_as(dp) for a in (self._y, self._r, self._u, self._info)]
        self.reset()

    def reset(self) -> None:
        """Back to the controller's initial state (estimate, input, trajectory guess)."""
        c = self._ctrl
        Z, U = c.trajectory
        dp = ctypes.POINTER(ctypes.c_double)
        z0 = np.ascontiguousarray(c.estimator.z_hat, dtype=float)
        u0 = np.ascontiguousarray(c.u, dtype=float)
        Z = np.ascontiguousarray(Z, dtype=float)
        U = np.ascontiguousarray(U, dtype=float)
        self._lib.nmpc_init(*(a.ctypes.data_as(dp) for a in (z0, u0, Z, U)))
        self._r_last = None
        #: Steps by source (``qp``, ``shifted_plan``, ``hold``) and QP statuses.
        self.counters: dict[str, Any] = {k: 0 for k in SOURCES}
        self.counters["statuses"] = {}
        self.last_info: dict[str, Any] = {}

    def make_step(self, y: Any, r: Any) -> np.ndarray:
        """One control step in C: measurement ``y`` and set-point ``r`` in, applied input out."""
        c = self._ctrl
        y_arr, y_ok = c._y_screen.check(y)
        r_arr, r_ok = c._screen_setpoint(r)
        if not r_ok:
            r_arr = self._r_last
        elif c._clip_setpoint:
            r_arr = np.minimum(np.maximum(r_arr, c._r_min), c._r_max)
        solve = r_arr is not None
        if solve:
            self._r_last = np.array(r_arr, dtype=float)
            self._r[:] = r_arr
        if y_ok:
            self._y[: y_arr.shape[0]] = y_arr
        py, pr, pu, pi = self._ptr
        self._lib.nmpc_step(py, int(bool(y_ok)), pr, int(solve), pu, pi)
        info = self._info
        source = SOURCES[int(info[0])]
        self.counters[source] += 1
        flag = int(info[1])
        status = (SolverStatus.INVALID_INPUT if not solve else
                  DAQP_STATUS_MAP.get(flag, SolverStatus.NUMERICAL_ERROR))
        st = self.counters["statuses"]
        st[status.value] = st.get(status.value, 0) + 1
        self.last_info = {"source": source, "daqp_exitflag": flag, "iterations": int(info[2]),
                          "primal_residual": float(info[3]), "reseeds": int(info[4]),
                          "accepted": bool(info[5]), "gate": int(info[6])}
        return self._u.copy()

    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The C step's estimate ``z_hat`` and trajectory guess ``(Z, U)``."""
        d = self._dims
        z = np.zeros(d["NZ"])
        Z = np.zeros((d["N"] + 1, d["NZ"]))
        U = np.zeros((d["NC"], d["NU"]))
        dp = ctypes.POINTER(ctypes.c_double)
        self._lib.nmpc_state(*(a.ctypes.data_as(dp) for a in (z, Z, U)))
        return z, Z, U


def compile_nmpc(ctrl: Any, work_dir: str | Path | None = None, cc: str = "gcc",
                 opt: str = DEFAULT_OPT, expand: bool = False,
                 precision: str = "double") -> CompiledNMPC:
    """Generate, compile (gcc) and load ``ctrl``'s RTI step as C; see :class:`CompiledNMPC`.

    ``opt``: gcc's optimisation flag (no fast-math and no FMA contraction at any level, so
    the numbers do not depend on it). ``expand``: the condensed QP as one SX graph (see
    :func:`~mpc_casadi.codegen.nmpc_generator.generate_nmpc`; gcc -O3 then takes about 80 s).
    ``precision``: ``"double"`` or ``"float"`` (the step's real type, see ``generate_nmpc``).

    Raises a :class:`~mpc_casadi.CodegenError` for a controller outside
    :data:`mpc_casadi.codegen.nmpc_generator.SCOPE`.
    """
    return CompiledNMPC(ctrl, work_dir, cc, opt, expand, precision)


__all__ = ["DEFAULT_OPT", "NMPC_FLAGS", "CompiledNMPC", "build_nmpc", "compile_nmpc"]
