"""Deprecated alias of :mod:`mpc_casadi.delphin2` (old submodule names work for a release)."""

import importlib
import sys
import warnings

from mpc_casadi.delphin2 import *  # noqa: F403
from mpc_casadi.delphin2 import __all__  # noqa: F401

warnings.warn(
    "mpc_casadi.models moved to mpc_casadi.delphin2 (mpc_casadi.models goes in the next release)",
    DeprecationWarning,
    stacklevel=2,
)

_OLD_NAMES = {
    "delphin2": "model",
    "delphin2_parameters": "parameters",
    "delphin2_features": "features",
    "delphin2_mpc": "presets",
    "delphin2_scenarios": "scenarios",
    "delphin2_study": "paper_study",
    "delphin2_nmpc": "nmpc_study",
}
for _old, _new in _OLD_NAMES.items():
    sys.modules[f"{__name__}.{_old}"] = importlib.import_module(f"mpc_casadi.delphin2.{_new}")
