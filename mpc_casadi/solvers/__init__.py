"""Deprecated alias of :mod:`mpc_casadi.qp.solvers` (old submodule names work for a release)."""

import importlib
import sys
import warnings

from mpc_casadi.qp.solvers import *  # noqa: F403
from mpc_casadi.qp.solvers import __all__  # noqa: F401

warnings.warn(
    "mpc_casadi.solvers moved to mpc_casadi.qp.solvers (the alias goes in the next release)",
    DeprecationWarning,
    stacklevel=2,
)

for _name in ("hildreth", "osqp_", "daqp_", "proxqp_", "qpsolvers_", "casadi_", "_common"):
    try:
        _module = importlib.import_module(f"mpc_casadi.qp.solvers.{_name}")
    except ImportError:  # an optional library is missing: that backend is absent here too
        continue
    sys.modules[f"{__name__}.{_name}"] = _module
