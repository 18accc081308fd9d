"""Loaders of the QP test sets shipped with the package (dense MPC QPs, Maros–Meszaros subset)."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpc_casadi.core.errors import MpcCasadiError
from mpc_casadi.qp.problem import QPProblem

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


MM_INFINITY = 9e19
"""|value| above this is an infinite bound in the Maros–Meszaros files (stored as about ±1e20)."""


@dataclass(frozen=True)
class ReferenceQP:
    """A test QP with its published optimum.

    Attributes
    ----------
    problem
        The QP (constant term excluded).
    offset
        Constant term r of the objective: the published value is ``½xᵀPx + qᵀx + offset``.
    optimum
        Published optimal objective value (including ``offset``).

    """

    problem: QPProblem
    offset: float
    optimum: float


def maros_meszaros_optima(folder: Path | None = None) -> dict[str, float]:
    """Parse the table of reference optima in the subset's README.md (``| NAME | value |``)."""
    folder = MAROS_MESZAROS_DIR if folder is None else Path(folder)
    readme = folder / "README.md"
    if not readme.is_file():
        raise TestSetNotFoundError(f"no README.md with reference optima in {folder}")
    out = {}
    for line in readme.read_text().splitlines():
        m = re.match(r"^\|\s*([A-Z0-9_]+)\s*\|\s*([-+0-9.eE]+)\s*\|\s*$", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def _mm_problem(path: Path) -> tuple[QPProblem, float]:
    """One Maros–Meszaros ``.mat`` file as a QPProblem: l ≤ Ax ≤ u split into A/G rows and box.

    Rows with l = u become equalities; rows with one nonzero entry become bounds on that
    variable (the tightest of several); the other rows become one or two rows of G x ≤ h.
    """
    import scipy.io

    d = scipy.io.loadmat(path)
    P = d["P"].toarray().astype(float)
    q = np.asarray(d["q"], dtype=float).reshape(-1)
    offset = float(np.asarray(d["r"], dtype=float).reshape(-1)[0]) if "r" in d else 0.0
    A = d["A"].toarray().astype(float)
    lo = np.asarray(d["l"], dtype=float).reshape(-1)
    up = np.asarray(d["u"], dtype=float).reshape(-1)
    lo = np.where(lo < -MM_INFINITY, -np.inf, lo)
    up = np.where(up > MM_INFINITY, np.inf, up)
    n = P.shape[0]
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    G_rows, h_vals, A_rows, b_vals = [], [], [], []
    for i in range(A.shape[0]):
        row = A[i]
        nz = np.flatnonzero(row)
        if lo[i] == up[i]:
            A_rows.append(row)
            b_vals.append(lo[i])
        elif nz.size == 1:
            j, a = int(nz[0]), row[nz[0]]
            bounds = sorted((lo[i] / a, up[i] / a))
            lb[j] = max(lb[j], bounds[0])
            ub[j] = min(ub[j], bounds[1])
        else:
            if np.isfinite(up[i]):
                G_rows.append(row)
                h_vals.append(up[i])
            if np.isfinite(lo[i]):
                G_rows.append(-row)
                h_vals.append(-lo[i])
    kw: dict[str, np.ndarray] = {}
    if G_rows:
        kw["G"], kw["h"] = np.array(G_rows), np.array(h_vals)
    if A_rows:
        kw["A"], kw["b"] = np.array(A_rows), np.array(b_vals)
    if np.isfinite(lb).any():
        kw["lb"] = lb
    if np.isfinite(ub).any():
        kw["ub"] = ub
    return QPProblem(P, q, **kw), offset


def load_maros_meszaros(
    names: list[str] | None = None, folder: Path | None = None
) -> dict[str, ReferenceQP]:
    """Load the shipped Maros–Meszaros subset (n ≤ 300) with the published optima.

    Returns ``{name: ReferenceQP}`` in alphabetical order.

    Raises
    ------
    TestSetNotFoundError
        If the folder or a named problem is missing, or a problem has no reference optimum.

    """
    folder = MAROS_MESZAROS_DIR if folder is None else Path(folder)
    optima = maros_meszaros_optima(folder)
    names = sorted(p.stem for p in folder.glob("*.mat")) if names is None else names
    out = {}
    for name in names:
        path = folder / f"{name}.mat"
        if not path.is_file() or name not in optima:
            raise TestSetNotFoundError(
                f"no Maros–Meszaros problem {name!r} with an optimum in {folder}"
            )
        problem, offset = _mm_problem(path)
        out[name] = ReferenceQP(problem, offset, optima[name])
    return out
