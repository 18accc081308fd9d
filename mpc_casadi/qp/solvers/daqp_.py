"""Native DAQP backend (``daqp.Model``): set up once, update q/h, warm start from the active set."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import daqp
import numpy as np

from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import positive_float, positive_int
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPSolution
from mpc_casadi.qp.solvers._common import box_vectors, check_bool, has_box, map_status

#: DAQP's infinity (its ``DAQP_INF``); ±inf bounds are passed as ±this value.
DAQP_INF = 1e30
#: DAQP's constraint-sense flags used here (``constants.h``).
SENSE_ACTIVE, SENSE_LOWER, SENSE_EQUALITY = 1, 2, 5

#: Every DAQP exit flag (``constants.h`` of DAQP 0.11) and its toolkit status.
STATUS_MAP: dict[int, SolverStatus] = {
    1: SolverStatus.SOLVED,  # DAQP_EXIT_OPTIMAL
    2: SolverStatus.SOLVED_INACCURATE,  # DAQP_EXIT_SOFT_OPTIMAL (soft constraints relaxed)
    3: SolverStatus.SOLVED_INACCURATE,  # DAQP_EXIT_CONSTRAINED_POINT (hierarchical, stopped)
    4: SolverStatus.SOLVED_INACCURATE,  # DAQP_EXIT_OPTIMAL_INEXACT
    5: SolverStatus.SOLVED_INACCURATE,  # DAQP_EXIT_FEASIBLE (branch and bound, unproven)
    -1: SolverStatus.PRIMAL_INFEASIBLE,  # DAQP_EXIT_INFEASIBLE
    -2: SolverStatus.NUMERICAL_ERROR,  # DAQP_EXIT_CYCLE
    -3: SolverStatus.DUAL_INFEASIBLE,  # DAQP_EXIT_UNBOUNDED
    -4: SolverStatus.MAX_ITER,  # DAQP_EXIT_ITERLIMIT
    -5: SolverStatus.NONCONVEX,  # DAQP_EXIT_NONCONVEX
    -6: SolverStatus.NUMERICAL_ERROR,  # DAQP_EXIT_OVERDETERMINED_INITIAL
    -7: SolverStatus.TIME_LIMIT,  # DAQP_EXIT_TIMELIMIT
    -8: SolverStatus.INVALID_INPUT,  # DAQP_EXIT_UNSUPPORTED
}

#: DAQP's names of its exit flags, for ``native_status``.
EXIT_NAMES: dict[int, str] = {
    1: "OPTIMAL", 2: "SOFT_OPTIMAL", 3: "CONSTRAINED_POINT", 4: "OPTIMAL_INEXACT",
    5: "FEASIBLE", -1: "INFEASIBLE", -2: "CYCLE", -3: "UNBOUNDED", -4: "ITERLIMIT",
    -5: "NONCONVEX", -6: "OVERDETERMINED_INITIAL", -7: "TIMELIMIT", -8: "UNSUPPORTED",
}


@dataclass(frozen=True)
class DaqpSettings:
    """Settings of :class:`DaqpBackend` (DAQP's own defaults unless stated).

    Attributes
    ----------
    primal_tol
        DAQP's primal feasibility tolerance.
    dual_tol
        DAQP's dual feasibility tolerance.
    iter_limit
        Cap on active-set iterations.
    eps_prox
        Proximal regularisation: negative selects it automatically for a singular P (DAQP's
        default), zero disables it, positive forces it.
    time_limit
        Seconds per solve (0 means none).
    warm_start
        Start each solve from the previous solve's active set (DAQP keeps its working set
        between solves); ``False`` starts every solve from the empty set.

    """

    primal_tol: float = 1e-6
    dual_tol: float = 1e-12
    iter_limit: int = 1000
    eps_prox: float = -1e-6
    time_limit: float = 0.0
    warm_start: bool = True

    def __post_init__(self) -> None:
        positive_float(self.primal_tol, "primal_tol")
        positive_float(self.dual_tol, "dual_tol")
        positive_int(self.iter_limit, "iter_limit")
        if not np.isfinite(float(self.eps_prox)):
            positive_float(self.eps_prox, "eps_prox")  # raises, naming the value
        positive_float(self.time_limit, "time_limit", allow_zero=True)
        check_bool(self.warm_start, "warm_start")

    def native(self) -> dict[str, float | int]:
        """Return the entries of ``daqp.Model.settings``."""
        return {
            "primal_tol": float(self.primal_tol),
            "dual_tol": float(self.dual_tol),
            "iter_limit": int(self.iter_limit),
            "eps_prox": float(self.eps_prox),
            "time_limit": float(self.time_limit),
        }


class DaqpBackend(QPBackend):
    """DAQP's dual active-set method through its set-up-once ``daqp.Model``.

    DAQP's form is ``bl ≤ [I; G; A] x ≤ bu`` where the first n rows are simple bounds (present
    only when the problem has lb/ub), G rows have ``bl = −inf`` and A rows are equalities
    (sense 5). Setup factorises P once; :meth:`update` pushes q and the bounds into the
    workspace. With ``warm_start`` the working set DAQP ends a solve with is where the next
    solve starts (the previous active set); after a failure or :meth:`reset_warm_start` the
    constraint senses are reset so the solve starts from the empty set. DAQP's multipliers λ
    (positive on an active upper bound, negative on a lower one) split into z_box, z and y.
    Exit flags map through :data:`STATUS_MAP`.
    """

    name: ClassVar[str] = "daqp"
    install_hint: ClassVar[str] = "pip install daqp"
    bound_kind: ClassVar[str] = "time"  # DAQP's own time_limit
    settings_type: ClassVar[type] = DaqpSettings

    def _setup(self) -> None:
        p = self.problem
        n = p.n
        self._nbox = n if has_box(p) else 0
        self._mG, self._mA = p.m_ineq, p.m_eq
        self._only_G = self._nbox == 0 and self._mA == 0 and self._mG > 0
        rows = [M for M in (p.G, p.A) if M is not None]
        A = np.vstack(rows) if rows else np.zeros((0, n))
        m = self._nbox + A.shape[0]
        sense = np.zeros(m, dtype=np.intc)
        sense[self._nbox + self._mG :] = SENSE_EQUALITY
        self._sense0 = sense
        bu, bl = self._bounds()
        self._bu = bu  # reused by _update when only h changes (G rows only)
        self._model = daqp.Model()
        self._model.settings = self.settings.native()
        flag, _ = self._model.setup(
            np.ascontiguousarray(p.P), np.ascontiguousarray(p.q), np.ascontiguousarray(A),
            bu, bl, sense.copy(),
        )
        self._setup_flag = int(flag)
        self._need_cold = False

    def _apply_time_limit(self, seconds: float) -> None:
        """DAQP's native ``time_limit`` (the settings' own limit wins when it is shorter)."""
        own = self.settings.time_limit
        native = self.settings.native()
        native["time_limit"] = float(min(seconds, own) if own > 0 else seconds)
        self._model.settings = native

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """DAQP's (bu, bl) for the current vectors, ±inf clipped to ±``DAQP_INF``."""
        p = self.problem
        if self._only_G:
            return np.minimum(p.h, DAQP_INF), np.full(self._mG, -DAQP_INF)
        up, lo = [], []
        if self._nbox:
            lb, ub = box_vectors(p)
            up.append(ub)
            lo.append(lb)
        if self._mG:
            up.append(p.h)
            lo.append(np.full(self._mG, -np.inf))
        if self._mA:
            up.append(p.b)
            lo.append(p.b)
        if not up:
            return np.zeros(0), np.zeros(0)
        bu = np.clip(np.concatenate(up), -DAQP_INF, DAQP_INF)
        bl = np.clip(np.concatenate(lo), -DAQP_INF, DAQP_INF)
        return bu, bl

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        if self._setup_flag < 0:
            return
        if self._only_G:  # the condensed MPC QP: bl stays −DAQP_INF, bu = min(h, DAQP_INF)
            h = changed.get("h")
            if h is None:
                self._model.update(f=self.problem.q)
                return
            np.minimum(h, DAQP_INF, out=self._bu)
            if "q" in changed:
                self._model.update(f=changed["q"], bupper=self._bu)
            else:
                self._model.update(bupper=self._bu)
            return
        kwargs: dict[str, np.ndarray] = {}
        if "q" in changed:
            kwargs["f"] = self.problem.q
        if changed.keys() - {"q"} and self._sense0.shape[0]:
            kwargs["bupper"], kwargs["blower"] = self._bounds()
        if kwargs:
            self._model.update(**kwargs)

    def _solve(self) -> QPSolution:
        p = self.problem
        if self._setup_flag < 0:
            flag = self._setup_flag
            return QPSolution(
                x=np.full(p.n, np.nan), status=map_status(STATUS_MAP, flag, SolverStatus.UNKNOWN),
                backend=self.name, native_status=f"setup failed: {EXIT_NAMES.get(flag, flag)}",
            )
        if (not self.settings.warm_start or self._warm is None) and self._sense0.shape[0]:
            self._model.update(sense=self._sense0)  # start from the empty working set
        x, _fval, flag, info = self._model.solve()
        flag = int(flag)
        status = map_status(STATUS_MAP, flag)
        lam = info["lam"]
        if flag > 0:
            self._warm = {"lam": lam}
        else:
            x = np.full(p.n, np.nan)
            self._warm = None
        nb, mG = self._nbox, self._mG
        return QPSolution(
            x=x,
            z=lam[nb : nb + mG] if p.G is not None else None,
            y=lam[nb + mG :] if p.A is not None else None,
            z_box=lam[:nb] if nb else None,
            status=status,
            backend=self.name,
            native_status=EXIT_NAMES.get(flag, str(flag)),
            iterations=int(info["iterations"]),
            info={"native_solve_time": float(info["solve_time"]), "lambda": lam},
        )


def solve_dense_once(
    P: np.ndarray, q: np.ndarray, G: np.ndarray | None, h: np.ndarray | None,
    A: np.ndarray | None, b: np.ndarray | None, lb: np.ndarray | None, ub: np.ndarray | None,
    initvals: np.ndarray | None = None, **options: float | int,
) -> tuple[np.ndarray, int, np.ndarray, int, int, dict]:
    """One ``daqp.solve`` (set-up and solve) in qpsolvers' layout: ``(x, flag, lam, ms, mG, info)``.

    The rows are those ``qpsolvers.solve_problem(..., solver="daqp")`` passes (simple bounds
    first when ``lb`` or ``ub`` is given, ±1e30 where absent, then G, then A as equalities,
    sense 5), so the answer is the one qpsolvers returns, without its problem and solution
    objects and with DAQP's own exit flag (which qpsolvers drops) and iteration count. ``ms``
    and ``mG`` split ``lam`` into ``z_box = lam[:ms]``, ``z = lam[ms:ms + mG]``, ``y`` the rest.
    Empty G or A blocks are left out, as the toolkit's qpsolvers backend does.
    """
    if G is not None and G.shape[0] == 0:
        G = h = None
    if A is not None and A.shape[0] == 0:
        A = b = None
    n = q.shape[0]
    meq = 0 if A is None else A.shape[0]
    mineq = 0 if G is None else G.shape[0]
    ms = ub.size if ub is not None else (lb.size if lb is not None else 0)
    mtot = ms + mineq + meq
    if ms == 0 and (mineq == 0 or meq == 0):
        bupper = h if mineq > 0 else (b if meq > 0 else np.zeros(0))
        blower = np.empty(mineq + meq)
        blower.fill(-DAQP_INF)
    else:
        bupper = np.empty(mtot)
        blower = np.full(mtot, -DAQP_INF)
        if ms > 0:
            bupper[:ms] = ub if ub is not None else DAQP_INF
            if lb is not None:
                blower[:ms] = lb
        if mineq > 0:
            bupper[ms : ms + mineq] = h
        if meq > 0:
            bupper[ms + mineq :] = b
    if mineq > 0 and meq > 0:
        Atot = np.empty((mineq + meq, n))
        Atot[:mineq] = G
        Atot[mineq:] = A
    elif mineq > 0:
        Atot = G
    elif meq > 0:
        Atot = A
    else:
        Atot = np.zeros((0, n))
    sense = np.zeros(mtot, dtype=np.intc)
    sense[ms + mineq :] = SENSE_EQUALITY
    x, _obj, flag, info = daqp.solve(P, q, Atot, bupper, blower, sense, primal_start=initvals,
                                     **options)
    return x, int(flag), info["lam"], ms, mineq, info
