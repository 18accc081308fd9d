"""ctypes wrapper of a compiled bundle: the generated C step callable like MPCController."""

from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Any

import numpy as np

from mpc_casadi.codegen.generator import CodegenResult
from mpc_casadi.core.errors import CodegenError, DimensionError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import to_float_array
from mpc_casadi.shell.fallback import STEP_SOURCES

_STATUSES = list(SolverStatus)


class CompiledController:
    """A generated controller loaded from its shared library.

    Parameters
    ----------
    result
        What :func:`~mpc_casadi.codegen.generate` returned (prefix, precision, sizes).
    library
        Path of the shared library from :func:`~mpc_casadi.codegen.build_shared`.

    Notes
    -----
    The OSQP variant keeps OSQP's solver workspace in global memory: one instance per loaded
    library.

    """

    def __init__(self, result: CodegenResult, library: str | Path) -> None:
        self.result = result
        self._lib = ctypes.CDLL(str(Path(library).resolve()))
        p = result.prefix
        self._real = ctypes.c_double if result.precision == "double" else ctypes.c_float
        self._dtype = np.float64 if result.precision == "double" else np.float32
        self.ny = int(result.dims["ny"])
        self.nu = int(result.dims["nu"])
        self.nx = int(result.dims["nx"])
        self.nd = int(result.dims.get("nd", 0))
        ptr = ctypes.POINTER(self._real)
        fns = {
            "init": ([ctypes.c_void_p], ctypes.c_int),
            "reset": ([ctypes.c_void_p], ctypes.c_int),
            "step": ([ctypes.c_void_p, ptr, ptr, ptr], ctypes.c_int),
            "set_disturbance": ([ctypes.c_void_p, ptr], ctypes.c_int),
            "iterations": ([ctypes.c_void_p], ctypes.c_int),
            "solver_status": ([ctypes.c_void_p], ctypes.c_int),
            "source": ([ctypes.c_void_p], ctypes.c_int),
            "state_estimate": ([ctypes.c_void_p], ptr),
            "workspace_size": ([], ctypes.c_ulong),
        }
        self._fn = {}
        for name, (args, res) in fns.items():
            try:
                fn = getattr(self._lib, f"{p}_{name}")
            except AttributeError as exc:
                raise CodegenError(f"{library} does not export {p}_{name}") from exc
            fn.argtypes = args
            fn.restype = res
            self._fn[name] = fn
        size = int(self._fn["workspace_size"]())
        self._ws = (ctypes.c_double * (size // 8 + 1))()  # 8-byte aligned storage
        self._y = np.zeros(self.ny, dtype=self._dtype)
        self._r = np.zeros(self.ny, dtype=self._dtype)
        self._u = np.zeros(self.nu, dtype=self._dtype)
        self._d = np.zeros(max(self.nd, 1), dtype=self._dtype)
        self.last_rc = 0
        if self._fn["init"](ctypes.byref(self._ws)) != 0:
            raise CodegenError("init failed")

    def _as_ptr(self, arr: np.ndarray) -> Any:
        return arr.ctypes.data_as(ctypes.POINTER(self._real))

    def reset(self) -> None:
        """Restart from the generated initial input (as :meth:`MPCController.reset`)."""
        self._fn["reset"](ctypes.byref(self._ws))

    def make_step(self, y: Any, r: Any, d: Any = None) -> np.ndarray:
        """One control step in C; returns the applied input (float64 copy).

        ``d``: the measured disturbance (``<prefix>_set_disturbance`` before the step), as in
        :meth:`MPCController.make_step`.

        Raises
        ------
        ValidationError
            When ``d`` is given to a controller generated without a measured disturbance.
        DimensionError
            When ``y``, ``r`` or ``d`` has the wrong length.
        CodegenError
            When the C step returns an error code (NaN input with ``on_invalid_input="raise"``).

        """
        if d is not None:
            if self.nd == 0:
                raise ValidationError(
                    "d was given but the controller was generated without a measured disturbance"
                )
            arr = to_float_array(d, "d").reshape(-1)
            if arr.shape[0] != self.nd:
                raise DimensionError(f"d must be a vector of length {self.nd}, got {arr.shape}")
            with np.errstate(over="ignore"):
                self._d[: self.nd] = arr.astype(self._dtype)
            rc = int(self._fn["set_disturbance"](ctypes.byref(self._ws), self._as_ptr(self._d)))
            if rc < 0:
                raise CodegenError(f"{self.result.prefix}_set_disturbance returned error {rc}")
        for name, val, buf in (("y", y, self._y), ("r", r, self._r)):
            arr = to_float_array(val, name).reshape(-1)
            if arr.shape[0] != self.ny:
                raise DimensionError(
                    f"{name} must be a vector of length {self.ny}, got {arr.shape}"
                )
            with np.errstate(over="ignore"):
                buf[:] = arr.astype(self._dtype)
        rc = int(self._fn["step"](ctypes.byref(self._ws), self._as_ptr(self._y),
                                  self._as_ptr(self._r), self._as_ptr(self._u)))
        self.last_rc = rc
        if rc < 0:
            raise CodegenError(f"{self.result.prefix}_step returned error code {rc}")
        return self._u.astype(float)

    @property
    def iterations(self) -> int:
        """Iterations of the last step's QP."""
        return int(self._fn["iterations"](ctypes.byref(self._ws)))

    @property
    def status(self) -> SolverStatus:
        """Solver status of the last step's QP."""
        return _STATUSES[int(self._fn["solver_status"](ctypes.byref(self._ws)))]

    @property
    def source(self) -> str:
        """Where the last input came from: ``"qp"``, ``"shifted_plan"`` or ``"hold"``."""
        return STEP_SOURCES[int(self._fn["source"](ctypes.byref(self._ws)))]

    @property
    def x_hat(self) -> np.ndarray:
        """Observer estimate after the last step."""
        p = self._fn["state_estimate"](ctypes.byref(self._ws))
        return np.array([p[i] for i in range(self.nx)], dtype=float)
