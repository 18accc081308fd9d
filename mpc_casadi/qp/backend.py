"""The QP backend protocol: set up once, update vectors, solve, verified by the toolkit."""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from mpc_casadi.core.errors import MpcCasadiError, SolverError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import as_vector, one_of, positive_float
from mpc_casadi.qp.certificates import (
    CertificateCheck,
    check_dual_certificate,
    check_primal_certificate,
    find_dual_certificate,
    find_primal_certificate,
)
from mpc_casadi.qp.problem import (
    MAX_MAGNITUDE,
    QPProblem,
    QPSolution,
    Residuals,
    check_bound_vectors,
    check_magnitude,
)

VERIFY_RULES = ("full", "residuals")


@dataclass(frozen=True)
class VerifySettings:
    """How the toolkit checks a backend's answer before calling it SOLVED or infeasible.

    A native "solved" stays SOLVED only when all five tests pass, each relative to the size of
    the problem's data at that point (the scales of :meth:`QPProblem.residuals`, as OSQP and
    the Maros–Meszaros benchmarks define relative tolerances), with an absolute floor:

    ============================  ==================================================
    primal residual               ≤ eps_abs + eps_rel · max(‖Gx‖, ‖h‖, ‖Ax‖, ‖b‖, ‖x‖, ‖lb‖, ‖ub‖)
                                  (capped at eps_rel·(1 + ‖h, b, lb, ub‖∞), the 0.1 rule)
    dual residual                 ≤ eps_abs + eps_rel · max(‖Px‖, ‖q‖, ‖Gᵀz‖, ‖Aᵀy‖, ‖z_box‖)
                                  (capped at eps_rel·(1 + ‖q‖∞))
    multiplier signs              same tolerance as the dual residual
    duality gap                   ≤ eps_abs · (1 + dual scale) · (1 + primal scale) +
                                  eps_gap_rel · (largest absolute term of the gap)
    complementarity               same tolerance as the gap
    ============================  ==================================================

    Otherwise the answer is ``SOLVED_INACCURATE``. A native infeasibility claim stays
    ``PRIMAL_INFEASIBLE`` / ``DUAL_INFEASIBLE`` only with a certificate that passes
    :mod:`mpc_casadi.qp.certificates` — the backend's own, its returned multipliers, or (with
    ``certify``) one the toolkit computes with an LP; an unverified claim becomes ``UNKNOWN``.

    Attributes
    ----------
    eps_rel
        Relative tolerance of the primal, dual and sign tests.
    eps_gap_rel
        Relative tolerance of the gap and complementarity tests (default 1e-7: the gap bounds
        the objective error, and with 1e-6 an unpolished OSQP answer on the Maros–Meszaros
        HS268 — terms of 2.9e4 cancelling to an optimum of 6e-7 — passed 8 % off in x).
    eps_abs
        Absolute floor (default 1e-12): what an all-zero data set is checked against. It is far
        below the data of a well-scaled problem and makes a problem with data near 1e-6 still
        be checked to about 1e-6 relative.
    check_dual
        Whether the dual residual, signs, gap and complementarity are checked (a backend that
        returns no duals cannot pass them).
    certify
        Compute a certificate with an LP when the backend's claim comes without a valid one.
    cert_time_limit
        Seconds allowed to that LP.
    rule
        ``"full"`` (the five tests above; the generated C step implements the same) or
        ``"residuals"``: the rule of mpc_casadi 0.1 — primal ≤ eps_rel·(1 + ‖h, b, lb, ub‖∞),
        dual and −min(z) ≤ eps_rel·(1 + ‖q‖∞), no gap, complementarity or box-sign test. It
        can be fooled (issue 9); kept to compare with 0.1 results (code generation refuses it).

    """

    eps_rel: float = 1e-6
    eps_abs: float = 1e-12
    eps_gap_rel: float = 1e-7
    check_dual: bool = True
    certify: bool = True
    cert_time_limit: float = 1.0
    rule: str = "full"

    def __post_init__(self) -> None:
        one_of(self.rule, "rule", VERIFY_RULES)
        positive_float(self.eps_rel, "eps_rel")
        positive_float(self.eps_gap_rel, "eps_gap_rel")
        positive_float(self.eps_abs, "eps_abs", allow_zero=True)
        positive_float(self.cert_time_limit, "cert_time_limit")
        for name in ("check_dual", "certify"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValidationError(
                    f"{name} must be one of [True, False], got {getattr(self, name)!r}"
                )

    @property
    def primal_tol(self) -> float:
        """The relative tolerance of the primal test (``eps_rel``; name kept from 0.1)."""
        return self.eps_rel

    @property
    def dual_tol(self) -> float:
        """The relative tolerance of the dual test (``eps_rel``; name kept from 0.1)."""
        return self.eps_rel

    def failures(
        self, res: Residuals, data_scale: float = np.inf, q_scale: float = np.inf
    ) -> list[str]:
        """Names and values of the tests a primal-dual point's residuals fail (empty: solved).

        ``data_scale`` = 1 + ‖h, b, lb, ub‖∞ (finite entries) and ``q_scale`` = 1 + ‖q‖∞ cap the
        primal and dual scales: the test is never looser than eps_rel·(1 + ‖data‖∞), the rule
        of mpc_casadi 0.1.
        """
        a, r = self.eps_abs, self.eps_rel
        if self.rule == "residuals":
            legacy = [("primal", res.primal, r * data_scale)]
            if self.check_dual:
                legacy += [("dual", res.dual, r * q_scale), ("sign", res.z_sign, r * q_scale)]
            return [f"{n} {v:.3g} > {t:.3g}" for n, v, t in legacy if not v <= t]
        checks = [("primal", res.primal, a + r * min(res.primal_scale, data_scale))]
        if self.check_dual:
            d_tol = a + r * min(res.dual_scale, q_scale)
            # floor a·(1 + ‖dual data‖)(1 + ‖primal data‖): the rounding of x itself (e.g. an
            # answer x ≈ 0 from cancellation, with large multipliers) must never decide the test
            g_tol = a * (1.0 + res.dual_scale) * (1.0 + res.primal_scale)
            g_tol += self.eps_gap_rel * res.gap_scale
            checks += [
                ("dual", res.dual, d_tol),
                ("sign", res.sign, d_tol),
                ("gap", res.gap, g_tol),
                ("complementarity", res.complementarity, g_tol),
            ]
        return [f"{name} {val:.3g} > {tol:.3g}" for name, val, tol in checks if not val <= tol]


class QPBackend(ABC):
    """Base class of every QP backend.

    A backend is built for one problem structure (P, G, A and which bounds exist), does its setup
    (factorisations, solver workspaces) once in ``__init__``, then accepts new vectors with
    :meth:`update` and solves with :meth:`solve`. :meth:`solve` always recomputes the residuals
    itself (see :class:`VerifySettings`): a native "solved" that fails the check is
    ``SOLVED_INACCURATE``, an infeasibility claim without a checked certificate is ``UNKNOWN``.

    Subclasses implement :meth:`_setup`, :meth:`_solve` and optionally :meth:`_update` (fast
    in-place update; the default re-runs :meth:`_setup`), :meth:`_apply_time_limit` (with
    ``bound_kind = "time"``), and set :attr:`rebuild_on_reset` when the library keeps state that
    only a new workspace forgets. Exceptions of the library during setup or update become
    :class:`SolverError`; during a solve they become the status ``NUMERICAL_ERROR``.

    Two rules make a backend recover from bad data (issue 18): a workspace is never rebuilt on
    the data of a failed solve — :meth:`reset_warm_start` only marks it stale and the next
    :meth:`solve` builds it from the data it is about to solve — and a backend with
    :attr:`rebuild_on_reset` also rebuilds when an update moves the scale of q or of the bounds
    by more than :data:`SCALE_JUMP` since the workspace was built (OSQP's cost scaling and
    adapted ρ, ProxQP's preconditioner and proximal parameters are tuned to the data they saw),
    or after a solve that ended without a verified answer (MAX_ITER, TIME_LIMIT, UNKNOWN,
    NUMERICAL_ERROR). A ``nonconvex`` claim of a library on a problem that passes the toolkit's
    convexity check (:meth:`QPProblem.is_convex`) is a numerical failure, ``NUMERICAL_ERROR``.
    """

    name: ClassVar[str] = ""
    install_hint: ClassVar[str] = ""
    settings_type: ClassVar[type] = object
    #: How :meth:`set_time_limit` bounds a solve: "time" (the library's own wall-clock limit,
    #: set by :meth:`_apply_time_limit`) or "process" (the library has none: with a limit set,
    #: every solve runs in a worker process that is killed when the limit is reached,
    #: :class:`mpc_casadi.qp.guard.ProcessGuard`).
    bound_kind: ClassVar[str] = "process"
    #: Whether :meth:`_apply_time_limit` rebuilds the workspace (then a margin raised after a
    #: late solve waits for the next rebuild instead of costing one at once).
    time_limit_rebuilds: ClassVar[bool] = False
    #: Whether :meth:`reset_warm_start` builds a new workspace (libraries with hidden state).
    rebuild_on_reset: ClassVar[bool] = False
    #: Whether the backend takes scipy.sparse P, G, A as they are (else it gets dense copies).
    accepts_sparse: ClassVar[bool] = False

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
        if verify is not None and not isinstance(verify, VerifySettings):
            raise ValidationError(f"verify must be VerifySettings, got {type(verify).__name__}")
        self.settings = settings
        self.verify = verify or VerifySettings()
        self.problem = problem if self.accepts_sparse else problem.densified()
        self.convex = problem.is_convex()
        self.time_limit: float | None = None
        self._native_margin = 0.0
        self._warm: dict[str, np.ndarray] | None = None
        self._dirty = False
        self._stale = False
        self._guard: Any = None
        t0 = time.perf_counter()
        self._guarded_setup()  # sets _scales (the data scales the workspace saw)
        self.setup_time = time.perf_counter() - t0

    @classmethod
    def worker_spec(cls) -> tuple[str, str, Any]:
        """``(module, attribute, argument)`` that rebuild this class in a worker process.

        ``getattr(import_module(module), attribute)`` is the class, or, with an argument, the
        factory that makes it (the registry's ``qpsolvers:<solver>`` and ``casadi:<plugin>``).
        """
        return cls.__module__, cls.__qualname__, None

    def _guarded_setup(self) -> None:
        """Run :meth:`_setup` (not for n = 0 or a non-convex P), wrapping library exceptions."""
        self._scales = _data_scales(self.problem)
        if not self.convex or self.problem.n == 0:
            return
        try:
            self._setup()
            if self.native_time_limit is not None:
                self._apply_time_limit(self.native_time_limit)
        except MpcCasadiError:
            raise
        except Exception as exc:
            raise SolverError(
                f"backend {self.name!r} failed to set up the problem (n={self.problem.n}, "
                f"{self.problem.m_ineq} inequalities, {self.problem.m_eq} equalities): "
                f"{type(exc).__name__}: {exc}"
            ) from exc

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

    def _apply_time_limit(self, seconds: float) -> None:
        """Apply a per-solve bound to the workspace (default: nothing can be set)."""
        del seconds

    @property
    def native_time_limit(self) -> float | None:
        """The limit given to the library: :attr:`time_limit` minus the backend's margin.

        The margin leaves time for what follows the library's return within the budget (the
        toolkit's residual check, a last iteration past the library's own clock test): it is
        :func:`native_margin` of the limit, raised by the overrun of any solve that still ended
        late (at most half the limit).
        """
        if self.time_limit is None:
            return None
        return self.time_limit - self._native_margin

    # -- public API -----------------------------------------------------------------------------
    def set_time_limit(self, seconds: float | None, *, reuse: QPBackend | None = None) -> None:
        """Bound every later solve to ``seconds`` of wall-clock time (``None``: no bound).

        Backends with ``bound_kind == "time"`` apply the library's own limit; "process"
        backends (no such limit in the library) solve in a worker process from now on, killed
        when a solve reaches the limit (:class:`~mpc_casadi.qp.guard.ProcessGuard`; about
        0.1–0.5 ms of overhead per solve). A solve stopped by the limit, or that ends without a
        verified answer after using it up, has the status ``TIME_LIMIT``; one that returns a
        verified answer late keeps it and is flagged with ``info["over_time_limit"]``.

        ``reuse``: a bounded backend of the same class and settings that is done with (e.g. the
        previous step's QP of a nonlinear controller): its process guard and worker are taken
        over and set up on this problem (a message to a running worker, no process start);
        ``reuse`` is left unbounded and must not be solved again.
        """
        if seconds is not None and not (type(seconds) is float and 0.0 < seconds < np.inf):
            seconds = positive_float(seconds, "time_limit")  # the per-step float skips this
        self.time_limit = seconds
        self._native_margin = 0.0 if seconds is None else native_margin(seconds)
        if not (self.convex and self.problem.n):
            return
        if seconds is not None:
            # the check's compiled kernel, loaded now: its first load in a process (20-33 ms,
            # measured) once made a killed solve's call end 25 ms past its limit
            self.problem._kernel()
        if self.bound_kind == "time":
            if seconds is not None:
                self._apply_time_limit(seconds - self._native_margin)
            return
        if seconds is None:
            if self._guard is not None:
                self._guard.close()
                self._guard = None
                self._stale = True  # the in-process workspace missed the worker's solves
        elif self._guard is None:
            from mpc_casadi.qp.guard import ProcessGuard

            old = None if reuse is None else reuse._guard
            if (
                old is not None and old.spec == self.worker_spec()
                and reuse.settings == self.settings
            ):
                reuse._guard, reuse.time_limit = None, None
                reuse._stale = True
                old.rebuild(self.problem)
                self._guard = old
            else:
                self._guard = ProcessGuard(self.worker_spec(), self.problem, self.settings)
                self._guard.wait_ready()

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
            When a vector has the wrong length, the problem has no such block, or a bound is
            impossible (h = −inf, lb = +inf, ub = −inf, lb > ub).
        SolverError
            When the library rejects the new vectors.

        """
        given = {"q": q, "h": h, "b": b, "lb": lb, "ub": ub}
        changed = {}
        for key, val in given.items():
            if val is None:
                continue
            current = getattr(self.problem, key)
            if current is None:
                raise ValidationError(f"cannot update {key}: the problem has no such vector")
            changed[key] = _fast_vector(val, key, current.shape[0])
        if not changed:
            return
        if "lb" in changed or "ub" in changed:
            lb = changed.get("lb", self.problem.lb)
            ub = changed.get("ub", self.problem.ub)
            if lb is not None and ub is not None and np.any(lb > ub):
                check_bound_vectors(lb=lb, ub=ub)
        self.problem = self.problem.with_vectors(changed)
        if self.rebuild_on_reset and not self._stale and _scale_jumped(self._scales, changed):
            self._stale = True  # the workspace was tuned to data of another scale
        if self.convex and self.problem.n and self._guard is None and not self._stale:
            try:
                self._update(changed)
            except MpcCasadiError:
                raise
            except Exception as exc:
                raise SolverError(
                    f"backend {self.name!r} rejected the update of {sorted(changed)}: "
                    f"{type(exc).__name__}: {exc}"
                ) from exc

    def reset_warm_start(self) -> None:
        """Forget any warm start, so the next solve is a cold one.

        Backends whose library keeps hidden state (active sets, proximal parameters, hot-start
        data: :attr:`rebuild_on_reset`) get a new workspace, built at the next :meth:`solve`
        from the data of that solve (never from the data of the failure that caused the
        reset): the next solve behaves as a freshly constructed backend.
        """
        self._warm = None
        if self._guard is not None:
            self._guard.request_reset()
        if self.rebuild_on_reset and self._dirty:
            self._dirty = False
            self._stale = True

    def raw_solve(self) -> QPSolution:
        """One library solve of the current (convex, n > 0) problem, not yet verified.

        Builds the workspace first when it is stale; library exceptions become
        ``NUMERICAL_ERROR``. :meth:`solve` calls it (in the process guard's worker for a
        "process" backend with a time limit) and then verifies the answer.
        """
        n = self.problem.n
        self._dirty = True
        try:
            if self._stale:  # a new workspace has no previous result to warm start from
                self._stale = False
                self._warm = None
                self._guarded_setup()
            return self._solve()
        except Exception as exc:  # a backend failure is a status, never a crash of the loop
            if isinstance(exc, SolverError):
                self._stale = True
            return QPSolution(
                x=np.full(n, np.nan),
                status=SolverStatus.NUMERICAL_ERROR,
                backend=self.name,
                native_status=f"{type(exc).__name__}: {exc}",
            )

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
        if n == 0:
            sol = _solve_empty(self.problem)
        elif self._guard is not None and self.time_limit is not None:
            self._dirty = True
            sol = self._guard.solve(self.problem, self.time_limit, self.name, t0)
        else:
            sol = self.raw_solve()
        elapsed = time.perf_counter() - t0
        if sol.status is SolverStatus.NONCONVEX:  # the toolkit's check passed: not the library's
            sol.info["unverified_claim"] = "nonconvex"
            sol.status = SolverStatus.NUMERICAL_ERROR
            sol.x = np.full(n, np.nan)
        sol.solve_time = elapsed  # wall-clock of the whole call (worker round trip included)
        if self.time_limit is not None and elapsed > self.time_limit:
            sol.info["over_time_limit"] = elapsed
            if sol.status in _BUDGET_LIKE:
                sol.info["status_before_time_limit"] = sol.status.value
                sol.status = SolverStatus.TIME_LIMIT
        sol.setup_time = self.setup_time
        sol.backend = self.name
        sol = self._verified(sol, t0)
        if self.rebuild_on_reset and sol.status in _REBUILD_AFTER:
            self.reset_warm_start()
        if self.time_limit is not None:
            total = time.perf_counter() - t0
            sol.info["call_time"] = total  # the whole call: solve, check, certificate
            if total > self.time_limit:
                sol.info["over_time_limit"] = total
                if self.bound_kind == "time":  # leave more room next time (measured overrun)
                    self._native_margin = min(
                        self._native_margin + (total - self.time_limit), 0.5 * self.time_limit
                    )
                    if not self.time_limit_rebuilds:  # else applied at the next rebuild
                        self._apply_time_limit(self.time_limit - self._native_margin)
        return sol

    def _verified(self, sol: QPSolution, t0: float | None = None) -> QPSolution:
        p = self.problem
        try:
            x = sol.x
            if not (type(x) is np.ndarray and x.ndim == 1 and x.dtype == np.float64):
                x = np.asarray(x, dtype=float).reshape(-1)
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
        res = sol.residuals
        dn = res.data_norm
        h_scale = 1.0 + (_inf_norm(p.h, p.b, p.lb, p.ub) if dn != dn else dn)
        sol.info["h_scale"] = h_scale
        if sol.status is SolverStatus.SOLVED:
            qn = res.q_norm
            q_scale = 1.0 + ((float(np.abs(p.q).max()) if p.n else 0.0) if qn != qn else qn)
            failed = self.verify.failures(sol.residuals, h_scale, q_scale)
            if failed:
                sol.status = SolverStatus.SOLVED_INACCURATE
                sol.info["downgraded"] = (
                    f"native status {sol.native_status!r} but {', '.join(failed)}"
                )
        elif sol.status in (SolverStatus.PRIMAL_INFEASIBLE, SolverStatus.DUAL_INFEASIBLE):
            limit = self.verify.cert_time_limit
            if self.time_limit is not None and t0 is not None:  # the LP shares the budget
                limit = min(limit, t0 + self.time_limit - native_margin(self.time_limit)
                            - time.perf_counter())
            self._certify(sol, limit)
        if not sol.status.has_iterate:
            self.reset_warm_start()
        return sol

    def _certify(self, sol: QPSolution, lp_time: float | None = None) -> None:
        """Keep an infeasibility claim only with a checked certificate; else make it UNKNOWN.

        ``lp_time``: seconds allowed to the toolkit's LP (default ``cert_time_limit``; none is
        run when less than a millisecond is left of the solve's budget).
        """
        lp_time = self.verify.cert_time_limit if lp_time is None else lp_time
        certify = self.verify.certify and lp_time > 1e-3
        p = self.problem.densified()
        primal = sol.status is SolverStatus.PRIMAL_INFEASIBLE
        cert = sol.info.get("certificate")
        checks: list[tuple[str, CertificateCheck]] = []
        if primal:
            candidates = []
            if isinstance(cert, tuple):
                candidates.append(("backend certificate", cert))
            candidates.append(("returned multipliers", (sol.z, sol.y, sol.z_box)))
            for source, (z, y, zb) in candidates:
                checks.append((source, check_primal_certificate(p, z, y, zb)))
                if checks[-1][1].valid:
                    sol.info["certificate"] = (z, y, zb)
                    break
            else:
                if certify:
                    found = find_primal_certificate(p, lp_time)
                    if found is not None:
                        checks.append(("toolkit LP", check_primal_certificate(p, *found)))
                        if checks[-1][1].valid:
                            sol.info["certificate"] = found
        else:
            if cert is not None and not isinstance(cert, tuple):
                checks.append(("backend certificate", check_dual_certificate(p, cert)))
            if (not checks or not checks[-1][1].valid) and certify:
                found_d = find_dual_certificate(p, lp_time)
                if found_d is not None:
                    checks.append(("toolkit LP", check_dual_certificate(p, found_d)))
                    if checks[-1][1].valid:
                        sol.info["certificate"] = found_d
        if checks and checks[-1][1].valid:
            sol.info["certificate_source"] = checks[-1][0]
            sol.info["certificate_check"] = checks[-1][1].detail
            return
        sol.info["unverified_claim"] = sol.status.value
        sol.info["certificate_check"] = "; ".join(f"{s}: {c.detail}" for s, c in checks) or (
            "no certificate"
        )
        sol.status = SolverStatus.UNKNOWN


#: Least seconds, and fraction of the limit, that a backend with a native time limit keeps
#: between the library's limit and the caller's (see :attr:`QPBackend.native_time_limit`).
NATIVE_MARGIN = 0.005
NATIVE_MARGIN_FRACTION = 0.1


def native_margin(seconds: float) -> float:
    """Seconds of a budget of ``seconds`` kept for the work after the library returns."""
    return min(max(NATIVE_MARGIN, NATIVE_MARGIN_FRACTION * seconds), 0.25 * seconds)


#: Factor by which the scale of q or of the bounds may move before a workspace tuned to the old
#: scale is rebuilt (see :class:`QPBackend`).
SCALE_JUMP = 1e3

#: Statuses that a solve ending after its time limit reports as TIME_LIMIT.
_BUDGET_LIKE = (SolverStatus.MAX_ITER, SolverStatus.UNKNOWN, SolverStatus.NUMERICAL_ERROR)
#: Statuses after which a backend with hidden state starts the next solve from a new workspace.
_REBUILD_AFTER = (
    SolverStatus.MAX_ITER, SolverStatus.TIME_LIMIT, SolverStatus.UNKNOWN,
    SolverStatus.NUMERICAL_ERROR,
)


def _data_scales(p: QPProblem) -> tuple[float, float]:
    """``(1 + ‖q‖∞, 1 + ‖h, b, lb, ub‖∞)`` over finite entries: the scales a workspace saw."""
    q = float(np.abs(p.q).max()) if p.n else 0.0
    return 1.0 + q, 1.0 + _inf_norm(p.h, p.b, p.lb, p.ub)


def _scale_jumped(scales: tuple[float, float], changed: dict[str, np.ndarray]) -> bool:
    """True when a changed vector's ‖·‖∞ left [scale/SCALE_JUMP, scale·SCALE_JUMP]."""
    for key, vec in changed.items():
        ref = scales[0] if key == "q" else scales[1]
        s = 1.0 + _inf_norm(vec)
        if key != "q" and s < ref:
            continue  # one bound vector shrinking says nothing about the others
        if s > ref * SCALE_JUMP or s * SCALE_JUMP < ref:
            return True
    return False


def _solve_empty(p: QPProblem) -> QPSolution:
    """The toolkit's own answer for n = 0: feasible iff 0 ≤ h and b = 0 (certificate e_i)."""
    z = np.zeros(p.m_ineq) if p.G is not None else None
    y = np.zeros(p.m_eq) if p.A is not None else None
    if p.G is not None and np.any(p.h < 0):
        z = np.zeros(p.m_ineq)
        z[int(np.argmin(p.h))] = 1.0
        status = SolverStatus.PRIMAL_INFEASIBLE
    elif p.A is not None and np.any(p.b != 0):
        y = np.zeros(p.m_eq)
        i = int(np.argmax(np.abs(p.b)))
        y[i] = -np.sign(p.b[i])
        status = SolverStatus.PRIMAL_INFEASIBLE
    else:
        status = SolverStatus.SOLVED
    return QPSolution(
        x=np.zeros(0), z=z, y=y, z_box=None, status=status, backend="",
        native_status="n = 0: decided by the toolkit",
    )


#: The infinite value each vector may hold (an absent bound); the other sign is impossible.
_ALLOWED_INF = {"q": 0.0, "b": 0.0, "h": np.inf, "ub": np.inf, "lb": -np.inf}


def _fast_vector(val: Any, key: str, size: int) -> np.ndarray:
    """Per-step check of an updated vector (float, length, NaN, impossible inf, magnitude)."""
    allowed = _ALLOWED_INF[key]
    if isinstance(val, np.ndarray) and val.dtype == np.float64 and val.shape == (size,):
        if float(np.add.reduce(np.abs(val))) <= MAX_MAGNITUDE:  # finite, no NaN, no huge entry
            return val
        total = float(np.add.reduce(val))  # NaN if any NaN or both infinities, else ±inf/finite
        if total == allowed:
            fin = val[np.isfinite(val)]
            if not fin.size or float(np.abs(fin).max()) <= MAX_MAGNITUDE:
                return val
    vec = as_vector(val, key, size, allow_inf=allowed != 0.0)
    if allowed != 0.0:
        check_bound_vectors(**{key: vec})
    check_magnitude(vec, key)
    return vec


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
