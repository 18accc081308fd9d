"""Hildreth's quadratic programming procedure (Wang 2009, §2.4), the seed paper's QP solver."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve
from scipy.linalg.lapack import dpotrs

from mpc_casadi.backend import QPBackend
from mpc_casadi.errors import ValidationError
from mpc_casadi.qp import QPSolution
from mpc_casadi.status import SolverStatus
from mpc_casadi.validation import one_of, positive_float, positive_int

from . import _hildreth_kernel
from ._common import box_vectors, check_bool

EQUALITY_MODES = ("pairs", "reject")


@dataclass(frozen=True)
class HildrethSettings:
    """Settings of :class:`HildrethBackend`.

    The defaults are the :meth:`accurate` preset; :meth:`paper` reproduces the onboard code.

    Attributes
    ----------
    max_iter
        Cap on Gauss–Seidel sweeps over the dual variables (one sweep visits every row once).
    tol
        Stop when the squared change of the multipliers over one sweep, Σ(λ − λ_prev)², is below
        ``tol`` (the paper's absolute rule; it can stop early on slowly converging problems,
        which the toolkit's residual check then reports as ``SOLVED_INACCURATE``).
    warm_start
        Start the sweeps from the previous solve's λ instead of zero.
    feas_tol
        Absolute slack of the "unconstrained optimum is feasible" test (Gx_unc ≤ h + feas_tol)
        and of the zero-row test (a zero row of G with h_i ≥ −feas_tol is skipped).
    infeas_check_every
        Every this many sweeps (and at the iteration cap) the last sweep's λ increment is tested
        as a Farkas certificate of primal infeasibility.
    infeas_tol
        Tolerance of that test (see :class:`HildrethBackend`).
    equalities
        How A x = b is handled: ``"pairs"`` (two opposite inequalities per row, y = λ⁺ − λ⁻) or
        ``"reject"`` (a :class:`~mpc_casadi.errors.ValidationError` at setup).

    """

    max_iter: int = 20000
    tol: float = 1e-22
    warm_start: bool = True
    feas_tol: float = 1e-12
    infeas_check_every: int = 10
    infeas_tol: float = 1e-6
    equalities: str = "pairs"

    def __post_init__(self) -> None:
        positive_int(self.max_iter, "max_iter")
        positive_float(self.tol, "tol")
        check_bool(self.warm_start, "warm_start")
        positive_float(self.feas_tol, "feas_tol", allow_zero=True)
        positive_int(self.infeas_check_every, "infeas_check_every")
        positive_float(self.infeas_tol, "infeas_tol")
        one_of(self.equalities, "equalities", EQUALITY_MODES)

    @classmethod
    def paper(cls) -> HildrethSettings:
        """Return the paper's onboard settings: 30 sweeps, Σ(Δλ)² < 10e-8, cold start."""
        return cls(max_iter=30, tol=10e-8, warm_start=False)

    @classmethod
    def accurate(cls) -> HildrethSettings:
        """Return settings that reach 1e-6 residuals where the dual iteration allows it."""
        return cls()


class HildrethBackend(QPBackend):
    """Hildreth's procedure: Gauss–Seidel coordinate descent on the dual of a strictly convex QP.

    All constraints are turned into rows of one system Ḡ x ≤ h̄ (G, then x ≤ ub, then −x ≤ −lb,
    then A and −A for equalities in ``"pairs"`` mode); rows whose right-hand side is +inf are
    skipped at solve time, so updates may switch bounds on and off. With
    L(x, λ) = ½xᵀPx + qᵀx + λᵀ(Ḡx − h̄) the minimiser in x is x = x_unc − P⁻¹Ḡᵀλ with
    x_unc = −P⁻¹q, and the dual problem is

        min_{λ ≥ 0} ½ λᵀHλ + λᵀK,   H = Ḡ P⁻¹ Ḡᵀ,   K = h̄ − Ḡ x_unc.

    Each sweep sets λ_i = max(0, −(K_i + Σ_{j≠i} H_ij λ_j) / H_ii) with the newest values. The
    implementation keeps g = Hλ and updates it only when a λ_i changes (identical iterates to the
    textbook row products, several times faster since most rows stay inactive).

    Setup does the only factorisation (Cholesky of P; P must be positive definite, else every
    solve returns ``INVALID_INPUT``). Statuses:

    ============================================  =====================
    outcome                                       SolverStatus
    ============================================  =====================
    unconstrained optimum feasible (0 sweeps)     SOLVED
    Σ(Δλ)² < tol                                  SOLVED (then verified)
    iteration cap                                 MAX_ITER (iterate kept)
    Farkas certificate found (see below)          PRIMAL_INFEASIBLE
    zero row with h_i < −feas_tol                 PRIMAL_INFEASIBLE
    P not positive definite                       INVALID_INPUT
    non-finite λ                                  NUMERICAL_ERROR
    ============================================  =====================

    Infeasibility rule: when the primal is infeasible the dual is unbounded below and λ grows
    linearly along a direction d ≥ 0 with Ḡᵀd = 0 and h̄ᵀd < 0. Every ``infeas_check_every``
    sweeps, d = max(λ_k − λ_{k−1}, 0) is accepted as that certificate when
    ‖Ḡᵀd‖∞ ≤ infeas_tol·‖d‖∞ and h̄ᵀd < −infeas_tol·‖d‖∞ (OSQP's test on the dual increment).
    """

    name: ClassVar[str] = "hildreth"
    #: Use the compiled sweep when a C compiler is available (class-wide switch, for tests).
    use_kernel: ClassVar[bool] = True
    install_hint: ClassVar[str] = "built in (needs only numpy and scipy)"
    settings_type: ClassVar[type] = HildrethSettings

    def _setup(self) -> None:
        p = self.problem
        n = p.n
        if p.m_eq and self.settings.equalities == "reject":
            raise ValidationError(
                "Hildreth backend: the problem has equality constraints and "
                "HildrethSettings.equalities='reject'; use equalities='pairs' or another backend"
            )
        blocks = []
        if p.G is not None:
            blocks.append(p.G)
        if p.ub is not None:
            blocks.append(np.eye(n))
        if p.lb is not None:
            blocks.append(-np.eye(n))
        if p.A is not None:
            blocks += [p.A, -p.A]
        self._G = np.vstack(blocks) if blocks else np.zeros((0, n))
        self._setup_error = ""
        try:
            chol = cho_factor(p.P, lower=True)
        except LinAlgError:
            self._setup_error = (
                "P is not positive definite: Hildreth's procedure needs a strictly convex QP "
                f"(smallest eigenvalue {p.min_eigenvalue():.3g})"
            )
            return
        self._chol = np.asfortranarray(chol[0])
        self._PinvGt = cho_solve(chol, self._G.T)
        self._H = self._G @ self._PinvGt
        self._H_rows = self._H.tolist()
        self._diag = np.diag(self._H).tolist()
        row_norm = np.max(np.abs(self._G), axis=1) if self._G.size else np.zeros(0)
        scale = float(row_norm.max()) if row_norm.size else 0.0
        self._zero_row = row_norm <= 1e-14 * max(scale, 1e-300)
        self._any_zero_row = bool(np.any(self._zero_row))
        self._only_G = p.G is not None and p.lb is None and p.ub is None and p.A is None

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        del changed  # everything vector-dependent is computed per solve

    def _rhs(self) -> np.ndarray:
        p = self.problem
        if self._only_G:
            return p.h
        parts = []
        if p.G is not None:
            parts.append(p.h)
        lb, ub = box_vectors(p)
        if p.ub is not None:
            parts.append(ub)
        if p.lb is not None:
            parts.append(-lb)
        if p.A is not None:
            parts += [p.b, -p.b]
        return np.concatenate(parts) if parts else np.zeros(0)

    def _solution(
        self, x: np.ndarray, lam: np.ndarray, status: SolverStatus, native: str, iters: int
    ) -> QPSolution:
        p = self.problem
        k = p.m_ineq
        z = lam[:k] if p.G is not None else None
        z_box = None
        if p.ub is not None or p.lb is not None:
            z_box = np.zeros(p.n)
            if p.ub is not None:
                z_box += lam[k : k + p.n]
                k += p.n
            if p.lb is not None:
                z_box -= lam[k : k + p.n]
                k += p.n
        y = lam[k : k + p.m_eq] - lam[k + p.m_eq :] if p.A is not None else None
        return QPSolution(
            x=x,
            z=z,
            y=y,
            z_box=z_box,
            status=status,
            backend=self.name,
            native_status=native,
            iterations=iters,
            info={"lambda": lam},
        )

    def _solve(self) -> QPSolution:
        s = self.settings
        p = self.problem
        m = self._G.shape[0]
        if self._setup_error:
            return QPSolution(
                x=np.full(p.n, np.nan),
                status=SolverStatus.INVALID_INPUT,
                backend=self.name,
                native_status=self._setup_error,
            )
        x_unc, info = dpotrs(self._chol, p.q, lower=1)
        if info != 0:
            raise ArithmeticError(f"LAPACK dpotrs failed with info={info}")
        x_unc = -x_unc
        hbar = self._rhs()
        K = hbar - self._G @ x_unc
        if not self._any_zero_row and m and np.isfinite(hbar).all() and K.min() >= -s.feas_tol:
            # the common case, decided with three vector operations
            return self._solution(
                x_unc, np.zeros(m), SolverStatus.SOLVED, "unconstrained optimum is feasible", 0
            )
        finite = np.isfinite(hbar)
        bad_zero = self._zero_row & finite & (hbar < -s.feas_tol)
        if np.any(bad_zero):
            i = int(np.flatnonzero(bad_zero)[0])
            return self._solution(
                x_unc,
                np.zeros(m),
                SolverStatus.PRIMAL_INFEASIBLE,
                f"constraint row {i} is zero but its right-hand side is {hbar[i]:.3g} < 0",
                0,
            )
        use = finite & ~self._zero_row
        if not np.any(use) or np.all(K[use] >= -s.feas_tol):
            return self._solution(
                x_unc, np.zeros(m), SolverStatus.SOLVED, "unconstrained optimum is feasible", 0
            )
        rows = np.flatnonzero(use).tolist()
        lam = [0.0] * m
        if s.warm_start and self._warm is not None:
            lam = np.where(use, self._warm["lam"], 0.0).tolist()
        lam, iters, status, native = self._sweeps(K, lam, rows, hbar)
        lam_arr = np.asarray(lam)
        if not np.all(np.isfinite(lam_arr)):
            return self._solution(
                np.full(p.n, np.nan),
                lam_arr,
                SolverStatus.NUMERICAL_ERROR,
                "multipliers became non-finite",
                iters,
            )
        x = x_unc - self._PinvGt @ lam_arr
        if status.has_iterate:
            self._warm = {"lam": lam_arr}
        return self._solution(x, lam_arr, status, native, iters)

    def _sweeps(
        self, K: np.ndarray, lam: list[float], rows: list[int], hbar: np.ndarray
    ) -> tuple[list[float], int, SolverStatus, str]:
        """Run Gauss–Seidel sweeps; return (λ, sweeps, status, native status).

        Uses the compiled sweep of :mod:`._hildreth_kernel` when it is available (the same
        operations in the same order, so the same numbers), else the pure-Python loop.
        """
        lib = _hildreth_kernel.load() if self.use_kernel else None
        if lib is None:
            return self._sweeps_python(K, lam, rows, hbar)
        s = self.settings
        lam_a = np.asarray(lam, dtype=float)
        g = self._H @ lam_a if any(lam) else np.zeros(len(lam))
        kern = _hildreth_kernel.SweepKernel(
            lib, self._H, K, np.asarray(self._diag), np.asarray(rows), lam_a, g
        )
        check, tol, max_iter = s.infeas_check_every, s.tol, s.max_iter
        it = 0
        while it < max_iter:
            test_at = min((it // check + 1) * check, max_iter)
            if test_at - 1 > it:
                done, st, d2 = kern.run(test_at - 1 - it, tol)
                it += done
                if st:
                    return self._sweep_end(kern.lam, it, st, d2, tol)
            before = kern.lam.copy()
            done, st, d2 = kern.run(1, tol)
            it += done
            if st:
                return self._sweep_end(kern.lam, it, st, d2, tol)
            if self._is_certificate(kern.lam - before, hbar):
                return (
                    kern.lam.tolist(),
                    it,
                    SolverStatus.PRIMAL_INFEASIBLE,
                    "dual increment is a Farkas certificate (multipliers grow without bound)",
                )
        return (
            kern.lam.tolist(),
            max_iter,
            SolverStatus.MAX_ITER,
            f"max_iter={max_iter} sweeps reached",
        )

    @staticmethod
    def _sweep_end(
        lam: np.ndarray, it: int, status: int, d2: float, tol: float
    ) -> tuple[list[float], int, SolverStatus, str]:
        if status == 1:
            return (
                lam.tolist(),
                it,
                SolverStatus.SOLVED,
                f"converged: sum(dlambda^2)={d2:.3g} < {tol:g}",
            )
        return lam.tolist(), it, SolverStatus.NUMERICAL_ERROR, "multipliers became non-finite"

    def _sweeps_python(
        self, K: np.ndarray, lam: list[float], rows: list[int], hbar: np.ndarray
    ) -> tuple[list[float], int, SolverStatus, str]:
        """The sweeps in pure Python (the reference the compiled kernel reproduces)."""
        s = self.settings
        H = self._H_rows
        Kl = K.tolist()
        g = (self._H @ np.asarray(lam)).tolist() if any(lam) else [0.0] * len(lam)
        diag = self._diag
        check = s.infeas_check_every
        tol = s.tol
        before = lam
        for it in range(1, s.max_iter + 1):
            testing = it % check == 0 or it == s.max_iter
            if testing:
                before = lam.copy()
            d2 = 0.0
            for i in rows:
                li = lam[i]
                new = li - (Kl[i] + g[i]) / diag[i]
                if new < 0.0:
                    new = 0.0
                d = new - li
                if d != 0.0:
                    lam[i] = new
                    d2 += d * d
                    g = [gj + d * hij for gj, hij in zip(g, H[i], strict=True)]
            if d2 < tol:
                return lam, it, SolverStatus.SOLVED, f"converged: sum(dlambda^2)={d2:.3g} < {tol:g}"
            if d2 != d2 or d2 == float("inf"):
                return lam, it, SolverStatus.NUMERICAL_ERROR, "multipliers became non-finite"
            if testing and self._is_certificate(np.asarray(lam) - np.asarray(before), hbar):
                return (
                    lam,
                    it,
                    SolverStatus.PRIMAL_INFEASIBLE,
                    "dual increment is a Farkas certificate (multipliers grow without bound)",
                )
        return lam, s.max_iter, SolverStatus.MAX_ITER, f"max_iter={s.max_iter} sweeps reached"

    def _is_certificate(self, delta: np.ndarray, hbar: np.ndarray) -> bool:
        d = np.maximum(delta, 0.0)
        size = float(np.max(d)) if d.size else 0.0
        if size <= 0.0:
            return False
        eps = self.settings.infeas_tol
        h_fin = np.where(np.isfinite(hbar), hbar, 0.0)
        return bool(np.max(np.abs(self._G.T @ d)) <= eps * size and float(h_fin @ d) < -eps * size)
