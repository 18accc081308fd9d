"""Hildreth's quadratic programming procedure (Wang 2009, §2.4), the seed paper's QP solver."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve
from scipy.linalg.lapack import dpotrs

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import one_of, positive_float, positive_int
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPSolution, Residuals
from mpc_casadi.qp.solvers import _hildreth_kernel
from mpc_casadi.qp.solvers._common import box_vectors, check_bool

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
        ``"reject"`` (a :class:`~mpc_casadi.core.errors.ValidationError` at setup).
    omega
        Over-relaxation factor ω of the sweep, λᵢ ← max(0, λᵢ − ω(Kᵢ + gᵢ)/Hᵢᵢ), in (0, 2);
        ω = 1 is the paper's Gauss–Seidel step (and bit-identical to it).
    finish
        Finish on the detected active set: once no multiplier has changed between zero and
        positive for ``finish_after`` sweeps, solve H_AA λ_A = −K_A for the positive set A
        exactly and stop if that point satisfies the KKT conditions (λ_A > 0 and every row
        feasible to ``finish_tol``); otherwise keep sweeping and try again after twice as many
        settled sweeps.
    finish_after
        Settled sweeps before a finishing attempt.
    finish_tol
        Relative primal tolerance of the finishing point's KKT test: (Hλ + K)ᵢ ≥
        −finish_tol·(1 + ‖K‖∞) on every row in use.
    time_limit
        Time budget of one solve in seconds (0: none), checked after every sweep: when it is
        used up the solve makes one last finishing attempt (with ``finish``) and otherwise
        returns ``TIME_LIMIT`` (the controller then falls back to its shifted plan). Either cap
        — this or ``max_iter`` — is reported per controller step in
        :attr:`~mpc_casadi.shell.records.StepRecord.budget_overrun`. A time budget makes the
        number of sweeps depend on the machine's load; leave it 0 where results must repeat.
    pivot_tol
        Setup refuses P whose smallest Cholesky pivot is ≤ pivot_tol·max|Pᵢⱼ| (singular to
        working precision): every solve then returns ``INVALID_INPUT`` naming that pivot.

    """

    max_iter: int = 20000
    tol: float = 1e-22
    warm_start: bool = True
    feas_tol: float = 1e-12
    infeas_check_every: int = 10
    infeas_tol: float = 1e-6
    equalities: str = "pairs"
    omega: float = 1.0
    finish: bool = False
    finish_after: int = 3
    finish_tol: float = 1e-9
    time_limit: float = 0.0
    pivot_tol: float = 1e-12

    def __post_init__(self) -> None:
        positive_int(self.max_iter, "max_iter")
        positive_float(self.tol, "tol")
        check_bool(self.warm_start, "warm_start")
        positive_float(self.feas_tol, "feas_tol", allow_zero=True)
        positive_int(self.infeas_check_every, "infeas_check_every")
        positive_float(self.infeas_tol, "infeas_tol")
        one_of(self.equalities, "equalities", EQUALITY_MODES)
        if not 0.0 < positive_float(self.omega, "omega") < 2.0:
            raise ValidationError(f"omega must be in (0, 2), got {self.omega!r}")
        check_bool(self.finish, "finish")
        positive_int(self.finish_after, "finish_after")
        positive_float(self.finish_tol, "finish_tol")
        positive_float(self.time_limit, "time_limit", allow_zero=True)
        positive_float(self.pivot_tol, "pivot_tol")

    @classmethod
    def paper(cls) -> HildrethSettings:
        """Return the paper's onboard settings: 30 sweeps, Σ(Δλ)² < 10e-8, cold start."""
        return cls(max_iter=30, tol=10e-8, warm_start=False)

    @classmethod
    def accurate(cls) -> HildrethSettings:
        """Return settings that reach 1e-6 residuals where the dual iteration allows it."""
        return cls()

    @classmethod
    def fast(cls) -> HildrethSettings:
        """Return :meth:`accurate` plus finishing on the active set after each settled sweep."""
        return cls(finish=True, finish_after=1)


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

    Setup does the only factorisation (Cholesky of P; P must be positive definite to working
    precision — smallest pivot > ``pivot_tol``·max|P| — else every solve returns
    ``INVALID_INPUT`` naming the pivot). With a C compiler the whole iteration (all sweeps, the
    infeasibility tests, the settled-set detection) is one compiled call on buffers bound at
    setup; without one the pure-Python loop gives the same numbers. Statuses:

    ============================================  =====================
    outcome                                       SolverStatus
    ============================================  =====================
    unconstrained optimum feasible (0 sweeps)     SOLVED
    Σ(Δλ)² < tol                                  SOLVED (then verified)
    finished on the active set (``finish``)       SOLVED (then verified)
    iteration cap                                 MAX_ITER (iterate kept)
    time budget used up (``time_limit``)          TIME_LIMIT (iterate in x)
    Farkas certificate found (see below)          PRIMAL_INFEASIBLE
    zero row with h_i < −feas_tol                 PRIMAL_INFEASIBLE
    P not positive definite                       INVALID_INPUT
    non-finite λ                                  NUMERICAL_ERROR
    ============================================  =====================

    When no sweep was needed the answer is x_unc with λ = 0, whose residuals are known without
    recomputation (primal max(0, −min K), dual 0 and gap 0 by construction of x_unc = −P⁻¹q);
    they are passed in ``info["known_residuals"]`` so the toolkit's check does not redo them.

    Infeasibility rule: when the primal is infeasible the dual is unbounded below and λ grows
    linearly along a direction d ≥ 0 with Ḡᵀd = 0 and h̄ᵀd < 0. Every ``infeas_check_every``
    sweeps, d = max(λ_k − λ_{k−1}, 0) is accepted as that certificate when
    ‖Ḡᵀd‖∞ ≤ infeas_tol·‖d‖∞ and h̄ᵀd < −infeas_tol·‖d‖∞ (OSQP's test on the dual increment).
    """

    name: ClassVar[str] = "hildreth"
    #: Use the compiled sweep when a C compiler is available (class-wide switch, for tests).
    use_kernel: ClassVar[bool] = True
    install_hint: ClassVar[str] = "built in (needs only numpy and scipy)"
    bound_kind: ClassVar[str] = "time"  # its own time budget, checked after every sweep

    def _apply_time_limit(self, seconds: float) -> None:
        """Nothing to set: :meth:`_iterate` reads ``self.time_limit`` at every solve."""
        del seconds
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
        self._kernel = None
        try:
            chol = cho_factor(p.P, lower=True)
        except LinAlgError:
            chol = None
        self._setup_error = _singularity(p.P, chol, self.settings.pivot_tol)
        if self._setup_error:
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
        self._make_kernel()

    def _make_kernel(self) -> None:
        """Bind the compiled iteration's buffers once (None: use the pure-Python loop)."""
        lib = _hildreth_kernel.load() if self.use_kernel else None
        self._kernel_flag = self.use_kernel
        self._rows_all = False
        if lib is None or not self._G.shape[0]:
            self._kernel = None
            return
        s = self.settings
        self._kernel = _hildreth_kernel.SolveKernel(
            lib, self._H, np.asarray(self._diag), self._G, max_iter=s.max_iter,
            check_every=s.infeas_check_every, tol=s.tol, infeas_tol=s.infeas_tol, omega=s.omega,
        )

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
        if self._only_G:
            return QPSolution(x=x, status=status, backend=self.name, z=lam,
                              native_status=native, iterations=iters, info={"lambda": lam})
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

    def _unconstrained(self, x_unc: np.ndarray, K: np.ndarray, m: int) -> QPSolution:
        """The 0-sweep answer x_unc, λ = 0, with its residuals known (see the class notes)."""
        sol = self._solution(
            x_unc, np.zeros(m), SolverStatus.SOLVED, "unconstrained optimum is feasible", 0
        )
        primal = max(0.0, -float(K.min())) if m else 0.0
        objective = 0.5 * float(self.problem.q @ x_unc)
        sol.info["known_residuals"] = Residuals(
            primal, 0.0, 0.0, objective=objective, complementarity=0.0, sign=0.0
        )
        return sol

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
        use: np.ndarray | None = None  # None: every row is in use (finite, non-zero)
        if not self._any_zero_row and m and np.isfinite(hbar).all():
            # the common case, decided with three vector operations
            if K.min() >= -s.feas_tol:
                return self._unconstrained(x_unc, K, m)
        else:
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
                return self._unconstrained(x_unc, K, m)  # every row: −K = Ḡx − h̄
        lam0 = None
        if s.warm_start and self._warm is not None:
            lam0 = self._warm["lam"] if use is None else np.where(use, self._warm["lam"], 0.0)
        lam_arr, iters, status, native = self._iterate(K, lam0, use, hbar)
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

    def _iterate(
        self, K: np.ndarray, lam0: np.ndarray | None, use: np.ndarray | None, hbar: np.ndarray
    ) -> tuple[np.ndarray, int, SolverStatus, str]:
        """Sweep (compiled or Python), finishing on settled active sets; return (λ, sweeps, …).

        ``use`` marks the rows in use (None: all, with a finite ``hbar``). The compiled
        iteration of :mod:`._hildreth_kernel` does the same operations in the same order as
        :class:`_PythonState`, so both give the same numbers.
        """
        s = self.settings
        m = self._G.shape[0]
        if self._kernel_flag != self.use_kernel:  # the class-wide switch changed (tests)
            self._make_kernel()
        kern = self._kernel
        if kern is not None:
            np.copyto(kern.K, K)
            if use is None:
                np.copyto(kern.hfin, hbar)
                nrows = m
                if not self._rows_all:
                    kern.rows[:m] = np.arange(m)
                    self._rows_all = True
            else:
                rows = np.flatnonzero(use)
                np.copyto(kern.hfin, np.where(np.isfinite(hbar), hbar, 0.0))
                kern.rows[: rows.shape[0]] = rows
                self._rows_all = False
                nrows = rows.shape[0]
            if lam0 is not None:  # H @ 0 is exactly 0: no need to test for a zero start
                np.copyto(kern.lam, lam0)
                np.copyto(kern.g, self._H @ lam0)
            else:
                kern.lam.fill(0.0)
                kern.g.fill(0.0)

            def run(start: int, settle: int, next_try: int, left: float) -> tuple[int, int, float]:
                return kern.run(nrows, start, settle, next_try, left)

            def current() -> np.ndarray:
                return kern.lam

            def finish() -> tuple[np.ndarray | None, int]:
                k = kern.finish(s.finish_tol)
                return (kern.fin.copy() if k else None), k
        else:
            rows_l = list(range(m)) if use is None else np.flatnonzero(use).tolist()
            state = _PythonState(self, K, lam0, rows_l, hbar, m)
            run, current = state.run, state.current

            def finish() -> tuple[np.ndarray | None, int]:
                fin = self._finish(K, state.current(), rows_l)
                return fin, (0 if fin is None else int(np.count_nonzero(fin)))
        settle = s.finish_after if s.finish else 0
        next_try = 2 * settle
        it = 0
        tol = s.tol
        budget = s.time_limit
        native = self.native_time_limit
        if native is not None:  # set_time_limit: the shorter of the two
            budget = min(budget, native) if budget > 0 else native
        deadline = time.perf_counter() + budget if budget > 0 else 0.0
        while True:
            left = max(deadline - time.perf_counter(), 1e-9) if deadline else 0.0
            it, st, d2 = run(it, settle, next_try, left)
            if st not in (4, 5):
                break
            lam_fin, n_act = finish() if s.finish else (None, 0)
            if lam_fin is not None:
                return lam_fin, it, SolverStatus.SOLVED, (
                    f"finished on the active set ({n_act} rows) after {it} sweeps"
                )
            if st == 5:
                return current().copy(), it, SolverStatus.TIME_LIMIT, (
                    f"time budget {budget:g} s used up after {it} sweeps"
                )
            settle, next_try = 2 * settle, 2 * it
        lam = current().copy()
        if st == 1:
            return lam, it, SolverStatus.SOLVED, f"converged: sum(dlambda^2)={d2:.3g} < {tol:g}"
        if st == 2:
            return lam, it, SolverStatus.NUMERICAL_ERROR, "multipliers became non-finite"
        if st == 3:
            return (
                lam,
                it,
                SolverStatus.PRIMAL_INFEASIBLE,
                "dual increment is a Farkas certificate (multipliers grow without bound)",
            )
        return lam, it, SolverStatus.MAX_ITER, f"max_iter={s.max_iter} sweeps reached"

    def _finish(self, K: np.ndarray, lam: np.ndarray, rows: list[int]) -> np.ndarray | None:
        """Exact multipliers on the set detected in ``lam`` if they satisfy KKT, else None.

        The set starts as the positive multipliers, largest first, that are linearly
        independent (a row is skipped when its pivot in the Cholesky factor of H_AA falls below
        1e-10·H_ii); then at most 4n + 4 repairs: drop the most negative exact multiplier, or
        add the most violated row (in place of the smallest multiplier when the set is full).
        The answer is accepted only when λ_A > 0 and every row in use is feasible to
        ``finish_tol``·(1 + ‖K‖∞). Pure-Python floats in the compiled kernel's order of
        operations (so both give the same numbers).
        """
        n = self.problem.n
        H = self._H_rows
        Kl = K.tolist()
        lam_l = lam.tolist()
        tol = self.settings.finish_tol * (1.0 + max(abs(Kl[j]) for j in rows))
        cand = sorted((i for i in rows if lam_l[i] > 0.0), key=lambda i: -lam_l[i])
        L: list[list[float]] = []
        act: list[int] = []
        for i in cand:
            if len(act) >= n:
                break
            row = _chol_row(H, L, act, i)
            if row is not None:
                L.append(row)
                act.append(i)
        if not act:
            return None
        for _ in range(4 * n + 4):
            k = len(act)
            v = [0.0] * k
            for a in range(k):
                s = -Kl[act[a]]
                for b in range(a):
                    s = s - L[a][b] * v[b]
                v[a] = s / L[a][a]
            for a in range(k - 1, -1, -1):
                s = v[a]
                for b in range(a + 1, k):
                    s = s - L[b][a] * v[b]
                v[a] = s / L[a][a]
            amin = 0
            for a in range(1, k):
                if v[a] < v[amin]:
                    amin = a
            if not v[amin] > 0.0:
                del act[amin]
                if not act:
                    return None
                L = []
                for a in range(len(act)):
                    row = _chol_row(H, L, act[:a], act[a])
                    if row is None:
                        return None
                    L.append(row)
                continue
            worst, smin = -1, 0.0
            for j in rows:
                s = Kl[j]
                Hj = H[j]
                for a in range(k):
                    s = s + Hj[act[a]] * v[a]
                if worst < 0 or s < smin:
                    worst, smin = j, s
            if smin >= -tol:
                out = np.zeros(lam.shape[0])
                out[act] = v
                return out
            if worst in act:
                return None
            if k >= n:  # a full set: the violated row replaces the smallest multiplier
                del act[amin]
                L = []
                for a in range(len(act)):
                    row = _chol_row(H, L, act[:a], act[a])
                    if row is None:
                        return None
                    L.append(row)
            row = _chol_row(H, L, act, worst)
            if row is None:
                return None
            L.append(row)
            act.append(worst)
        return None

    def _is_certificate(self, delta: np.ndarray, hbar: np.ndarray) -> bool:
        d = np.maximum(delta, 0.0)
        size = float(np.max(d)) if d.size else 0.0
        if size <= 0.0:
            return False
        eps = self.settings.infeas_tol
        h_fin = np.where(np.isfinite(hbar), hbar, 0.0)
        return bool(np.max(np.abs(self._G.T @ d)) <= eps * size and float(h_fin @ d) < -eps * size)


class _PythonState:
    """The pure-Python iteration (the reference the compiled kernel reproduces)."""

    def __init__(
        self,
        backend: HildrethBackend,
        K: np.ndarray,
        lam0: np.ndarray | None,
        rows: list[int],
        hbar: np.ndarray,
        m: int,
    ) -> None:
        self.b = backend
        self.K = K.tolist()
        self.rows = rows
        self.hbar = hbar
        self.lam = lam0.tolist() if lam0 is not None else [0.0] * m
        self.g = (
            (backend._H @ np.asarray(self.lam)).tolist() if any(self.lam) else [0.0] * m
        )

    def current(self) -> np.ndarray:
        return np.asarray(self.lam)

    def run(
        self, start: int, settle: int, next_try: int, time_left: float
    ) -> tuple[int, int, float]:
        """Sweep on from sweep ``start``; (sweeps, status, Σ(Δλ)²) with the kernel's codes."""
        t0 = time.perf_counter()
        b = self.b
        s = b.settings
        H, diag, Kl, rows = b._H_rows, b._diag, self.K, self.rows
        lam, g = self.lam, self.g
        check, tol, omega = s.infeas_check_every, s.tol, s.omega
        before = lam
        steady = 0
        d2 = 0.0
        for it in range(start + 1, s.max_iter + 1):
            testing = it % check == 0 or it == s.max_iter
            if testing:
                before = lam.copy()
            d2 = 0.0
            crossed = False
            for i in rows:
                li = lam[i]
                step = (Kl[i] + g[i]) / diag[i]
                if omega != 1.0:
                    step = omega * step
                new = li - step
                if new < 0.0:
                    new = 0.0
                d = new - li
                if d != 0.0:
                    crossed = crossed or ((li > 0.0) != (new > 0.0))
                    lam[i] = new
                    d2 += d * d
                    g = [gj + d * hij for gj, hij in zip(g, H[i], strict=True)]
            self.g = g
            if d2 < tol:
                return it, 1, d2
            if d2 != d2 or d2 == float("inf"):
                return it, 2, d2
            if testing and b._is_certificate(np.asarray(lam) - np.asarray(before), self.hbar):
                return it, 3, d2
            steady = 0 if crossed else steady + 1
            if settle > 0 and (steady >= settle or it >= next_try):
                return it, 4, d2
            if time_left > 0 and it < s.max_iter and time.perf_counter() - t0 >= time_left:
                return it, 5, d2
        return max(start, s.max_iter), 0, d2


def _chol_row(H: list[list[float]], L: list[list[float]], act: list[int], i: int) -> list | None:
    """Next row of the Cholesky factor of H over ``act`` + [i]; None when row i is dependent."""
    hii = H[i][i]
    piv = hii
    k = len(act)
    row = [0.0] * (k + 1)
    for a in range(k):
        c = H[act[a]][i]
        for b in range(a):
            c = c - L[a][b] * row[b]
        c = c / L[a][a]
        row[a] = c
        piv = piv - c * c
    if not piv > 1e-10 * hii:
        return None
    row[k] = math.sqrt(piv)
    return row


def _cholesky_pivots(P: np.ndarray) -> np.ndarray:
    """Pivots of the Cholesky (LDLᵀ without pivoting) of P, up to the first one ≤ 0."""
    A = np.array(P, dtype=float)
    out = []
    for k in range(A.shape[0]):
        d = float(A[k, k])
        out.append(d)
        if not d > 0.0:
            break
        col = A[k + 1 :, k]
        A[k + 1 :, k + 1 :] -= np.outer(col, col) / d
    return np.asarray(out)


def _singularity(P: np.ndarray, chol: tuple | None, pivot_tol: float) -> str:
    """Empty if P is positive definite to working precision, else the refusal message."""
    n = P.shape[0]
    if not n:
        return ""
    pivots = _cholesky_pivots(P) if chol is None else np.diag(chol[0]) ** 2
    k = int(np.argmin(pivots))
    scale = float(np.abs(P).max())
    limit = pivot_tol * scale
    if chol is not None and pivots[k] > limit:
        return ""
    return (
        f"P is singular to working precision: smallest Cholesky pivot {pivots[k]:.3g} "
        f"(row {k}) ≤ pivot_tol·max|P| = {limit:.3g}; Hildreth's procedure needs a strictly "
        "convex QP"
    )
