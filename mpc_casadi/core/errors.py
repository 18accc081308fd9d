"""Exception hierarchy: every error raised by mpc_casadi derives from MpcCasadiError."""

from __future__ import annotations


class MpcCasadiError(Exception):
    """Root of every exception raised by mpc_casadi."""


class ValidationError(MpcCasadiError, ValueError):
    """An input value is invalid (wrong value, order, definiteness, ...)."""


class DimensionError(ValidationError):
    """An array has the wrong shape."""


class BackendNotAvailableError(MpcCasadiError, ImportError):
    """A QP backend was requested that is unknown or whose package is not installed."""


class SolverError(MpcCasadiError):
    """A QP backend failed in a way that cannot be reported as a status."""


class CodegenError(MpcCasadiError):
    """C code generation, compilation or execution failed."""


class ConcurrentUseError(MpcCasadiError, RuntimeError):
    """A controller was called from a second thread while it was stepping.

    One controller object serves one thread at a time; give each thread its own controller.
    """
