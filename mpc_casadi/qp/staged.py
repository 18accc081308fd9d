"""Stage-structured QPs: an optimal-control QP with its stages declared, for Riccati solvers."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError
from mpc_casadi.qp.problem import CONVEXITY_TOL, QPProblem


@dataclass(frozen=True, eq=False)
class StageStructure:
    """Stages of a QP whose variables are ordered ``[x_0 u_0 x_1 u_1 … x_N]``.

    Attributes
    ----------
    nx, nu
        State and input sizes of each stage 0…N (``nu[N] = 0``; ``nx[0] = 0`` is allowed: an
        eliminated initial state).
    eq_stage
        For each row of ``A``: the stage k of the dynamics row ``x_{k+1} = A_k x_k + B_k u_k``
        (rows of one stage consecutive, written ``A_k x_k + B_k u_k − x_{k+1} = b``).
    ineq_stage
        For each row of ``G``: the stage whose ``x_k, u_k`` alone it involves.
    convex
        True when the Hessian is known to be positive semidefinite by construction (None: the
        eigenvalue test decides).
    key
        A name of the sparsity patterns: equal keys promise equal patterns of ``P``, ``G``
        and ``A`` (solver workspaces are cached under it).

    """

    nx: tuple[int, ...]
    nu: tuple[int, ...]
    eq_stage: np.ndarray
    ineq_stage: np.ndarray
    convex: bool | None = None
    key: str = ""

    def __post_init__(self) -> None:
        if len(self.nx) != len(self.nu) or len(self.nx) < 1:
            raise DimensionError(
                f"nx and nu need one entry per stage 0…N, got {len(self.nx)} and {len(self.nu)}"
            )
        if self.nu[-1] != 0:
            raise DimensionError(f"the last stage has no input, got nu[N] = {self.nu[-1]}")
        counts = np.bincount(self.eq_stage, minlength=self.N).astype(int)
        if self.N and not np.array_equal(counts[: self.N], np.asarray(self.nx[1:])):
            raise DimensionError(
                f"stage k needs nx[k+1] dynamics rows; got {counts.tolist()} rows for "
                f"nx[1:] = {list(self.nx[1:])}"
            )

    @property
    def N(self) -> int:
        """Number of stages with dynamics (the horizon)."""
        return len(self.nx) - 1

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(sum(self.nx) + sum(self.nu))

    def ng(self) -> list[int]:
        """Number of rows of ``G`` in each stage 0…N."""
        return np.bincount(self.ineq_stage, minlength=self.N + 1).astype(int).tolist()


@dataclass(frozen=True)
class StagedQP(QPProblem):
    """A :class:`QPProblem` (sparse or dense) with its :class:`StageStructure`.

    Every backend solves it as an ordinary QP; a structure-exploiting one (``"hpipm"``)
    reads :attr:`stages`.
    """

    stages: Any = None

    def is_convex(self, tol: float = CONVEXITY_TOL) -> bool:
        """The structural answer when the stages declare one (default tolerance), else the test."""
        known = None if self.stages is None else self.stages.convex
        if known is None or tol != CONVEXITY_TOL:
            return super().is_convex(tol)
        return bool(known)


def staged_qp(stages: StageStructure, **arrays: Any) -> StagedQP:
    """A :class:`StagedQP` from already-consistent arrays, without validating them again.

    For per-step QPs whose structure was validated once; non-finite data goes through the
    validating constructor (which raises naming the bad array).
    """
    finite = True
    for key in ("q", "b", "h"):
        v = arrays.get(key)
        if v is not None and key != "h" and not np.isfinite(v).all():
            finite = False
    for key in ("P", "A", "G"):
        M = arrays.get(key)
        if M is not None and not np.isfinite(getattr(M, "data", M)).all():
            finite = False
    h = arrays.get("h")
    if h is not None and np.isnan(h).any():
        finite = False
    if not finite:
        return StagedQP(**arrays, stages=stages)
    qp = object.__new__(StagedQP)
    for name in ("P", "q", "G", "h", "A", "b", "lb", "ub"):
        object.__setattr__(qp, name, arrays.get(name))
    object.__setattr__(qp, "stages", stages)
    return qp


__all__ = ["StageStructure", "StagedQP", "staged_qp"]
