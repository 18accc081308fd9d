"""Loader of the dense MPC QP test set shipped with the package (``data/mpc_qpbenchmark_dense``)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .errors import MpcCasadiError
from .qp import QPProblem

ENV_VAR = "MPC_CASADI_QP_TESTSET"
DATA_DIR = Path(__file__).resolve().parent / "data"
"""Folder of the test sets shipped with the package (each with its LICENSE and README)."""
DENSE_DIR = DATA_DIR / "mpc_qpbenchmark_dense"
MAROS_MESZAROS_DIR = DATA_DIR / "maros_meszaros_small"


class TestSetNotFoundError(MpcCasadiError, FileNotFoundError):
    """The QP test-set folder could not be located."""

    __test__ = False  # not a pytest test class despite the name


def testset_dir() -> Path:
    """Return the test-set folder: ``$MPC_CASADI_QP_TESTSET`` if set, else the packaged copy.

    Raises
    ------
    TestSetNotFoundError
        If the folder holds no ``.npz`` files.

    """
    env = os.environ.get(ENV_VAR)
    folder = Path(env) if env else DENSE_DIR
    if folder.is_dir() and any(folder.glob("*.npz")):
        return folder
    raise TestSetNotFoundError(
        f"QP test set not found in {folder}; set {ENV_VAR} to a folder with the .npz files"
    )


def _natural_key(name: str) -> tuple[str, int]:
    m = re.match(r"(.*?)(\d+)$", name)
    return (m.group(1), int(m.group(2))) if m else (name, -1)


def testset_names(folder: Path | None = None) -> list[str]:
    """Return the problem names (file stems) in natural order (LIPMWALK0, 1, …, 29, WHLIPBAL0…)."""
    folder = testset_dir() if folder is None else Path(folder)
    names = sorted((p.stem for p in folder.glob("*.npz")), key=_natural_key)
    if not names:
        raise TestSetNotFoundError(
            f"no .npz files in {folder}; set {ENV_VAR} to the test-set folder"
        )
    return names


def load_problem(name: str, folder: Path | None = None) -> QPProblem:
    """Load one test problem ``name`` (keys P, q, G, h; any of A, b, lb, ub if present)."""
    folder = testset_dir() if folder is None else Path(folder)
    path = folder / f"{name}.npz"
    if not path.is_file():
        raise TestSetNotFoundError(f"no test problem {name!r} in {folder}")
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in ("P", "q", "G", "h", "A", "b", "lb", "ub") if k in data}
    return QPProblem(**arrays)


def load_testset(
    folder: Path | None = None, names: list[str] | None = None
) -> dict[str, QPProblem]:
    """Load the test set (or the named subset) as an ordered ``{name: QPProblem}``."""
    folder = testset_dir() if folder is None else Path(folder)
    names = testset_names(folder) if names is None else names
    return {n: load_problem(n, folder) for n in names}
