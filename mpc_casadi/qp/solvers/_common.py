"""Helpers shared by the QP backends: constraint stacking, dual splitting and settings checks."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.problem import QPProblem


def check_bool(value: Any, name: str) -> bool:
    """Return ``value`` if it is a bool, else raise listing the allowed values."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValidationError(f"{name} must be one of [True, False], got {value!r}")
    return bool(value)


def map_status(
    table: Mapping[Any, SolverStatus], native: Any, default: SolverStatus = SolverStatus.UNKNOWN
) -> SolverStatus:
    """Look a native status up in a backend's explicit mapping table (``default`` if absent)."""
    try:
        return table.get(native, default)
    except TypeError:  # unhashable native status
        return default


def box_vectors(problem: QPProblem) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(lb, ub)`` with ±inf where the problem has no bound."""
    n = problem.n
    lb = np.full(n, -np.inf) if problem.lb is None else problem.lb
    ub = np.full(n, np.inf) if problem.ub is None else problem.ub
    return lb, ub


def has_box(problem: QPProblem) -> bool:
    """Return True when the problem has a lower or upper bound vector."""
    return problem.lb is not None or problem.ub is not None


@dataclass(frozen=True)
class Stacked:
    """Rows of the two-sided form l ≤ C x ≤ u, in the order G, A, box (identity)."""

    C: np.ndarray
    lo: np.ndarray
    up: np.ndarray
    m_ineq: int
    m_eq: int
    n_box: int

    def split(
        self, dual: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """Split a stacked dual vector into ``(z, y, z_box)`` (None for an absent block)."""
        dual = np.asarray(dual, dtype=float).reshape(-1)
        i, e = self.m_ineq, self.m_ineq + self.m_eq
        z = dual[:i] if self.m_ineq else None
        y = dual[i:e] if self.m_eq else None
        z_box = dual[e : e + self.n_box] if self.n_box else None
        return z, y, z_box


def stack(problem: QPProblem, *, with_box: bool = True) -> Stacked:
    """Build ``l ≤ C x ≤ u`` from G x ≤ h, A x = b and (if ``with_box``) lb ≤ x ≤ ub.

    ``C`` is a scipy.sparse CSC matrix when the problem is sparse, else a dense array.
    """
    n = problem.n
    sparse = problem.is_sparse
    C, lo, up = [], [], []
    if problem.G is not None:
        C.append(problem.G)
        lo.append(np.full(problem.m_ineq, -np.inf))
        up.append(problem.h)
    if problem.A is not None:
        C.append(problem.A)
        lo.append(problem.b)
        up.append(problem.b)
    n_box = n if with_box and has_box(problem) else 0
    if n_box:
        lb, ub = box_vectors(problem)
        C.append(sp.identity(n, format="csc") if sparse else np.eye(n))
        lo.append(lb)
        up.append(ub)
    if not C:
        empty = sp.csc_matrix((0, n)) if sparse else np.zeros((0, n))
        return Stacked(empty, np.zeros(0), np.zeros(0), 0, 0, 0)
    mat = sp.vstack(C, format="csc") if sparse else np.vstack(C)
    return Stacked(
        mat, np.concatenate(lo), np.concatenate(up), problem.m_ineq, problem.m_eq, n_box
    )


def stacked_bounds(problem: QPProblem, stacked: Stacked) -> tuple[np.ndarray, np.ndarray]:
    """Recompute ``(l, u)`` of an existing stacking for the problem's current vectors."""
    lo, up = stacked.lo.copy(), stacked.up.copy()
    i, e = stacked.m_ineq, stacked.m_ineq + stacked.m_eq
    if stacked.m_ineq:
        up[:i] = problem.h
    if stacked.m_eq:
        lo[i:e] = problem.b
        up[i:e] = problem.b
    if stacked.n_box:
        lb, ub = box_vectors(problem)
        lo[e:] = lb
        up[e:] = ub
    return lo, up
