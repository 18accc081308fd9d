"""The QP backend protocol: set up once, update vectors, solve, verified by the toolkit."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .errors import ValidationError
from .qp import QPProblem, QPSolution
from .status import SolverStatus
from .validation import as_vector, positive_float


@dataclass(frozen=True)
class VerifySettings:
    """How the toolkit checks a backend's answer before calling it SOLVED.

    Attributes
    ----------
    primal_tol, dual_tol
        Absolute tolerances on the primal residual (largest constraint violation) and the dual
        residual ‖Px + q + Gᵀz + …‖∞, scaled by ``1 + ‖h‖∞`` and ``1 + ‖q‖∞`` respectively.
    check_dual
        Whether the dual residual is checked (a backend that returns no duals cannot pass it).

    """

    primal_tol: float = 1e-6
    dual_tol: float = 1e-6
    check_dual: bool = True

    def __post_init__(self) -> None:
        positive_float(self.primal_tol, "primal_tol")
        positive_float(self.dual_tol, "dual_tol")


class QPBackend(ABC):
    """Base class of every QP backend.

    A backend is built for one problem structure (P, G, A and which bounds exist), does its setup
    (factorisations, solver workspaces) once in ``__init__``, then accepts new vectors with
    :meth:`update` and solves with :meth:`solve`. :meth:`solve` always recomputes the residuals
    itself and downgrades a native "solved" that fails the check to ``SOLVED_INACCURATE``.

    Subclasses implement :meth:`_setup`, :meth:`_solve` and optionally :meth:`_update` (fast
    in-place update; the default re-runs :meth:`_setup`).
    """

    name: ClassVar[str] = ""
    install_hint: ClassVar[str] = ""
    settings_type: ClassVar[type] = object

    def __init__(
        self,
        problem: QPProblem,
        settings: Any | None = None,
        verify: VerifySettings | None = None,
    ) -> None:
        if not isinstance(problem, QPProblem):
            raise ValidationError(f"problem must be a QPProblem, got {type(problem).__name__}")
        if settings is None:
            settings = self.settings_type()
        elif not isinstance(settings, self.settings_type):
            raise ValidationError(
                f"settings for backend {self.name!r} must be {self.settings_type.__name__}, "
                f"got {type(settings).__name__}"
            )
        self.settings = settings
        self.verify = verify or VerifySettings()
        self.problem = problem
        self.convex = problem.is_convex()
        self._warm: dict[str, np.ndarray] | None = None
        t0 = time.perf_counter()
        if self.convex:
            self._setup()
        self.setup_time = time.perf_counter() - t0

    # -- to implement ---------------------------------------------------------------------------
    @abstractmethod
    def _setup(self) -> None:
        """Build the backend's workspace for ``self.problem``."""

    @abstractmethod
    def _solve(self) -> QPSolution:
        """Solve ``self.problem``; return x, duals, native status mapped onto SolverStatus."""

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        """Push changed vectors into the workspace (default: set up again)."""
        del changed
        self._setup()

    # -- public API -----------------------------------------------------------------------------
    def update(
        self,
        *,
        q: Any = None,
        h: Any = None,
        b: Any = None,
        lb: Any = None,
        ub: Any = None,
    ) -> None:
        """Replace some vectors of the problem; the matrices stay fixed.

        Raises
        ------
        DimensionError, ValidationError
            When a vector has the wrong length or the problem has no such block.

        """
        given = {"q": q, "h": h, "b": b, "lb": lb, "ub": ub}
        changed = {}
        for key, val in given.items():
            if val is None:
                continue
            current = getattr(self.problem, key)
            if current is None:
                raise ValidationError(f"cannot update {key}: the problem has no such vector")
            changed[key] = _fast_vector(val, key, current.shape[0], key in ("h", "lb", "ub"))
        if not changed:
            return
        self.problem = self.problem.with_vectors(changed)
        if self.convex:
            self._update(changed)

    def reset_warm_start(self) -> None:
        """Forget any warm start (after a failure, or to compare cold solves)."""
        self._warm = None

    def solve(self) -> QPSolution:
        """Solve the current problem and return a verified :class:`QPSolution`."""
        n = self.problem.n
        if not self.convex:
            return QPSolution(
                x=np.full(n, np.nan),
                status=SolverStatus.NONCONVEX,
                backend=self.name,
                native_status="rejected by the toolkit's convexity check (P not PSD)",
                info={"min_eigenvalue": self.problem.min_eigenvalue()},
            )
        t0 = time.perf_counter()
        try:
            sol = self._solve()
        except Exception as exc:  # a backend failure is a status, never a crash of the loop
            sol = QPSolution(
                x=np.full(n, np.nan),
                status=SolverStatus.NUMERICAL_ERROR,
                backend=self.name,
                native_status=f"{type(exc).__name__}: {exc}",
            )
        elapsed = time.perf_counter() - t0
        if not sol.solve_time:
            sol.solve_time = elapsed
        sol.setup_time = self.setup_time
        sol.backend = self.name
        return self._verified(sol)

    def _verified(self, sol: QPSolution) -> QPSolution:
        p = self.problem
        try:
            x = np.asarray(sol.x, dtype=float).reshape(-1)
            if x.shape[0] != p.n:
                raise ValueError(f"x has length {x.shape[0]}, expected {p.n}")
            known = sol.info.pop("known_residuals", None)  # exact by construction (backend's)
            sol.residuals = known if known is not None else p.residuals(x, sol.z, sol.y, sol.z_box)
        except (TypeError, ValueError) as exc:
            sol.x = np.full(p.n, np.nan)
            sol.status = SolverStatus.NUMERICAL_ERROR
            sol.native_status = f"malformed answer from backend: {exc}"
            self.reset_warm_start()
            return sol
        sol.x = x
        if sol.residuals.primal != np.inf:  # finite x: the objective came with the residuals
            sol.objective = sol.residuals.objective
        h_scale = 1.0 + _inf_norm(p.h, p.b, p.lb, p.ub)
        sol.info["h_scale"] = h_scale
        if sol.status is SolverStatus.SOLVED:
            q_scale = 1.0 + (float(np.abs(p.q).max()) if p.n else 0.0)
            ok = sol.residuals.primal <= self.verify.primal_tol * h_scale
            if self.verify.check_dual:
                ok = ok and sol.residuals.dual <= self.verify.dual_tol * q_scale
                if sol.z is not None and np.size(sol.z):
                    # dual feasibility: inequality multipliers must be ≥ 0
                    ok = ok and float(sol.z.min()) >= -self.verify.dual_tol * q_scale
            if not ok:
                sol.status = SolverStatus.SOLVED_INACCURATE
                sol.info["downgraded"] = (
                    f"native status {sol.native_status!r} but residuals {sol.residuals}"
                )
        if not sol.status.has_iterate:
            self.reset_warm_start()
        return sol


def _fast_vector(val: Any, key: str, size: int, allow_inf: bool) -> np.ndarray:
    """Per-step check of an updated vector: float, right length, no NaN (no inf unless allowed)."""
    if isinstance(val, np.ndarray) and val.dtype == np.float64 and val.shape == (size,):
        total = float(np.add.reduce(val))
        if total == total and (allow_inf or abs(total) != np.inf):  # NaN/inf-free fast path
            return val
    return as_vector(val, key, size, allow_inf=allow_inf)


def n_or_zero(v: np.ndarray | None) -> int:
    """Length of an optional vector (0 for None)."""
    return 0 if v is None else int(v.shape[0])


def _inf_norm(*vectors: np.ndarray | None) -> float:
    """Largest finite |entry| of the given vectors (0 when there is none)."""
    best = 0.0
    for v in vectors:
        if v is not None and v.size:
            a = np.abs(v)
            m = float(a.max())
            if m == np.inf:
                fin = a[np.isfinite(a)]
                m = float(fin.max()) if fin.size else 0.0
            best = max(best, m)
    return best
