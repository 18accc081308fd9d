"""HPIPM (Riccati interior point, the library CasADi ships) on stage-structured QPs."""

from __future__ import annotations

import ctypes
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, ClassVar

import casadi as ca
import numpy as np
import scipy.sparse as sp

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import one_of, positive_float, positive_int
from mpc_casadi.qp.backend import QPBackend, VerifySettings
from mpc_casadi.qp.problem import QPSolution, Residuals
from mpc_casadi.qp.solvers import _hpipm_kernel
from mpc_casadi.qp.solvers._common import box_vectors, map_status
from mpc_casadi.qp.staged import StagedQP

HPIPM_MODES = ("speed_abs", "speed", "balance", "robust")

#: HPIPM's return flags (``stats()["return_status"]``) and the toolkit's statuses.
STATUS_MAP: dict[int, SolverStatus] = {
    0: SolverStatus.SOLVED,
    1: SolverStatus.MAX_ITER,
    2: SolverStatus.NUMERICAL_ERROR,  # minimum step length
    3: SolverStatus.NUMERICAL_ERROR,  # NaN in the computations
    4: SolverStatus.PRIMAL_INFEASIBLE,  # inconsistent equality constraints
}

#: Direct path under a time limit: solves whose measured costs the iteration cap remembers.
COST_WINDOW = 20
#: Direct path under a time limit: the factor on the worst remembered cost per iteration and
#: per call. Measured on the Delphin2 structured RTI (60 steps each, load 2-3.5): the worst
#: over the median cost per iteration was 1.09 at N = Nc = 200, 3.3 at N = Nc = 50 and 22 at
#: N = 50, Nc = 8 (single solves descheduled by the loaded machine); the worst of the window
#: already holds such outliers, the factor covers what the window has not seen yet.
COST_SAFETY = 2.0


@dataclass(frozen=True)
class HpipmSettings:
    """Settings of :class:`HpipmBackend`.

    Attributes
    ----------
    mode
        HPIPM's preset (``"speed_abs"``, ``"speed"``, ``"balance"``, ``"robust"``).
    iter_max
        Interior-point iteration cap. Under a time limit (direct path) a solve's cap is the
        smaller of this and what the measured cost allows (see :class:`HpipmBackend`).
    tol
        HPIPM's stationarity, equality and inequality tolerances.
    comp_tol
        HPIPM's complementarity tolerance. Measured on 60 Delphin2 RTI QPs (N = 25–50): all
        four at 1e-10, 1 answer failed the toolkit's duality-gap test; all at 1e-12, 2 stopped
        at the iteration cap; (1e-12, 1e-11) solved all 60 in 6.2 iterations on average.
    inf
        What an infinite bound becomes inside HPIPM (the plugin bounds every variable). With
        CasADi's 1e8, and with 1e6, HPIPM met its complementarity tolerance on none of the
        Delphin2 NMPC QPs tried (iteration cap every time); with 1e4 it solved them in 4–7
        iterations. An answer that reaches this artificial bound fails the toolkit's residual
        check (a multiplier on a bound the problem does not have): it is never passed off as
        solved. Scale the problem (or raise ``inf``) if a variable can exceed it. Used by the
        plugin path only: the direct path passes only the finite bounds.
    direct
        Call HPIPM directly (the library and headers the CasADi wheel ships, through a small
        C layer built once; :mod:`mpc_casadi.qp.solvers._hpipm_kernel`): the workspace is
        kept between solves and no artificial bound is added. Falls back to the ``conic``
        plugin without a C compiler or for a pattern the direct path does not map (rows of
        G, Hessian entries coupling two stages).
    block_size
        Direct path: HPIPM's partial condensing, this many stages with inputs per block
        (1: none). Measured on the Delphin2 RTI (``experiments/nmpc_speed/hpipm_options.py``):
        block 2 saved 4–18 % per step with the same statuses; blocks 4 and 8 saved 3–28 %
        but 2–25 % of their answers failed the toolkit's residual check.
    condense_tail
        Direct path: the stages without inputs at the end (the moves held after Nc) condensed
        into one block. Measured: 2.79 → 2.14 ms per step at N = 50, Nc = 8 and 5.85 → 4.12
        ms at N = 200, Nc = 8, every answer solved, inputs equal to 1e-11.

    """

    mode: str = "balance"
    iter_max: int = 60
    tol: float = 1e-12
    comp_tol: float = 1e-11
    inf: float = 1e4
    direct: bool = True
    block_size: int = 1
    condense_tail: bool = True

    def __post_init__(self) -> None:
        one_of(self.mode, "mode", HPIPM_MODES)
        positive_int(self.iter_max, "iter_max")
        positive_float(self.tol, "tol")
        positive_float(self.comp_tol, "comp_tol")
        positive_float(self.inf, "inf")
        positive_int(self.block_size, "block_size")
        if not isinstance(self.condense_tail, (bool, np.bool_)):
            raise ValidationError(
                f"condense_tail must be True or False, got {self.condense_tail!r}"
            )

    def blocks(self, nu: np.ndarray, two_sided: bool) -> np.ndarray | None:
        """HPIPM's partial-condensing blocks (stages per block) for stages with inputs ``nu``.

        ``block_size`` stages per block where the stages have inputs; with
        ``condense_tail`` the stages without inputs at the end (moves held after Nc) form
        one block. None: no partial condensing (also when a bound is one-sided: the
        condensed QP turns bounds of the eliminated states into general rows, and a
        one-sided one would need HPIPM's masks there).
        """
        N = len(nu) - 1
        if not two_sided or (self.block_size <= 1 and not self.condense_tail):
            return None
        with_u = int(np.max(np.flatnonzero(np.asarray(nu[:N]) > 0), initial=-1)) + 1
        tail = N - with_u if self.condense_tail else 0
        head = N - tail
        out = [min(self.block_size, head - i) for i in range(0, head, self.block_size)]
        if tail:
            out.append(tail)
        return np.array(out, dtype=int) if len(out) < N else None

    def conic_options(self, nx: list[int], nu: list[int], ng: list[int]) -> dict[str, Any]:
        """The ``ca.conic`` options for these stages."""
        t = self.tol
        return {
            "N": len(nx) - 1, "nx": nx, "nu": nu, "ng": ng, "inf": self.inf,
            "error_on_fail": False,
            "hpipm": {"mode": self.mode, "iter_max": self.iter_max, "res_g_max": t,
                      "res_b_max": t, "res_d_max": t, "res_m_max": self.comp_tol},
        }


#: Built conic Functions and row permutations per (pattern key, settings): the NMPC builds a
#: new backend every step for the same pattern; the plugin's set-up is done once.
_WORKSPACES: dict[tuple[str, HpipmSettings], tuple[Any, ...]] = {}


class HpipmBackend(QPBackend):
    """HPIPM on a :class:`~mpc_casadi.qp.staged.StagedQP`: directly, or by ``ca.conic``.

    Direct path (``HpipmSettings.direct``, a QP without G; see :class:`_DirectMap`): the
    data go into HPIPM's stage blocks of a workspace kept per pattern; the answer's
    residuals are the toolkit's, computed in C. Plugin path: the constraint rows are
    reordered into HPIPM's stage order (dynamics rows of stage k, then
    the rows of G of stage k), ``Gx ≤ h`` becomes ``−inf ≤ Gx ≤ h`` and ``Ax = b`` two equal
    bounds; the multipliers are mapped back (CasADi's: positive at an active upper bound, so
    ``z``, ``y`` and ``z_box`` follow qpsolvers' convention). Not in
    :func:`~mpc_casadi.qp.solvers.available_backends` (it needs the stages); listed by
    :func:`~mpc_casadi.qp.solvers.structured_backends`.

    Time limit (:meth:`~mpc_casadi.qp.backend.QPBackend.set_time_limit`). HPIPM has no clock
    of its own. On the direct path the solve stays in process, bounded by an iteration cap:
    for fixed dimensions one interior-point iteration (a Riccati factorisation and its
    solves) has a nearly fixed cost, which the C layer measures at every solve; the cap is
    ``min(iter_max, floor((s − f) / c))`` for the ``s`` seconds left of
    :attr:`native_time_limit`, with ``c`` and ``f`` :data:`COST_SAFETY` × the worst cost per
    iteration and per call (the rest: staging, condensing, copies) of the last
    :data:`COST_WINDOW` solves (:class:`_IterationClock`; a workspace that has not solved yet
    is timed on one solve when the limit is set). A solve stopped by the cap, or with no
    iteration left, is ``TIME_LIMIT`` (no answer passed on); as for every backend with a
    limit of its own, a solve that still ends past the limit is flagged
    (``over_time_limit``; a verified answer is kept, an unfinished one becomes
    ``TIME_LIMIT``), widens this backend's margin, and its measured cost lowers the caps of
    the next :data:`COST_WINDOW` solves of the workspace. Limits: the cap is a
    prediction from the last solves; a process descheduled in the middle of an iteration,
    or data that make an iteration much slower than those measured (HPIPM's LQ
    re-factorisation on an ill-conditioned step, denormal arithmetic), can end past the
    limit — the after-call check reports it, nothing interrupts the library. The plugin
    path (``direct=False``, or a pattern the direct path does not map) cannot set a cap per
    call: it is bounded by the process guard (:attr:`bound_kind` ``"process"`` on that
    instance).
    """

    name: ClassVar[str] = "hpipm"
    install_hint: ClassVar[str] = "pip install casadi (the wheel ships the hpipm plugin)"
    settings_type: ClassVar[type] = HpipmSettings
    accepts_sparse: ClassVar[bool] = True
    #: The direct path is bounded in process (an iteration cap from the measured cost, see
    #: :class:`_IterationClock`); a backend on the plugin path sets "process" for itself.
    bound_kind: ClassVar[str] = "time"

    def __init__(self, problem: Any, settings: Any | None = None,
                 verify: VerifySettings | None = None) -> None:
        """Set up HPIPM for ``problem`` (see :class:`QPBackend`).

        A QP of the stage structure (the same :class:`~mpc_casadi.qp.staged.StageStructure`
        object, patterns and finite bounds), settings and verification settings as the last
        backend set up on the direct path takes over that backend's fresh state and
        workspace without repeating the checks and the map look-up: the nonlinear
        controller builds one backend per step (0.14 ms measured at N = 50, Nc = 8, now a
        few µs).
        """
        st = getattr(problem, "stages", None)
        seed = _SEEDS.get(st.key) if type(problem) is StagedQP and st is not None \
            and st.key else None
        if seed is not None and _seed_fits(seed, problem, settings, verify):
            t0 = time.perf_counter()
            self.__dict__.update(seed)
            self.problem = problem
            # the data scales serve only backends that rebuild on reset (not this one)
            self._scales = None
            self.setup_time = time.perf_counter() - t0
            return
        super().__init__(problem, settings, verify)
        if st is not None and st.key and getattr(self, "_map", None) is not None \
                and self.convex and type(problem) is StagedQP:
            _SEEDS[st.key] = dict(self.__dict__)

    def _setup(self) -> None:
        p = self.problem
        st = getattr(p, "stages", None)
        if not isinstance(p, StagedQP) or st is None:
            raise ValidationError(
                "backend 'hpipm' needs a stage-structured QP (mpc_casadi.qp.staged.StagedQP)"
            )
        self._map = None
        self.bound_kind = "time"  # type: ignore[misc]  # this instance's bound (see class)
        if self.settings.direct:
            self._map = self._direct_map(p, st)
            if self._map is not None:
                return
        # the plugin has no limit of its own: with a limit set, solves run in the guard
        self.bound_kind = "process"  # type: ignore[misc]
        cache_key = (st.key, self.settings) if st.key else None
        ws = _WORKSPACES.get(cache_key) if cache_key is not None else None
        if ws is None or not _same_pattern(ws[-1], p):
            ws = self._workspace(p, st)
            if cache_key is not None:
                _WORKSPACES[cache_key] = ws
        self._solver, self._perm, self._inv, self._src, self._call, _ = ws
        # rows already in HPIPM's order and no G (the structured NMPC QP): data passed as is
        self._in_order = p.G is None and bool(np.array_equal(self._perm, np.arange(p.m_eq)))

    def _direct_map(self, p: StagedQP, st: Any) -> _DirectMap | None:
        """The direct workspace of this pattern (cached), or None when it does not apply."""
        lib = _hpipm_kernel.library()
        if lib is None or p.G is not None or p.A is None or not sp.issparse(p.P) \
                or not sp.issparse(p.A):
            return None
        lb, ub = box_vectors(p)
        fin_lb, fin_ub = np.isfinite(lb), np.isfinite(ub)
        key = ("direct", st.key, self.settings, fin_lb.tobytes(), fin_ub.tobytes())
        dm = _WORKSPACES.get(key) if st.key else None
        if dm is not None and dm.same_pattern(p):
            return dm
        dm = _DirectMap.build(lib, p, st, fin_lb, fin_ub, self.settings)
        if dm is not None and st.key:
            _WORKSPACES[key] = dm
        return dm

    def _workspace(self, p: StagedQP, st: Any) -> tuple[Any, ...]:
        n = p.n
        m_eq, m_in = p.m_eq, p.m_ineq
        A = sp.csc_matrix(p.A) if p.A is not None else sp.csc_matrix((0, n))
        G = sp.csc_matrix(p.G) if p.G is not None else sp.csc_matrix((0, n))
        eq_stage = np.asarray(st.eq_stage, dtype=int)
        in_stage = np.asarray(st.ineq_stage, dtype=int)
        # rows of [A; G] in HPIPM's order: stage by stage, dynamics rows first
        order = []
        for k in range(st.N + 1):
            order.extend(np.flatnonzero(eq_stage == k).tolist())
            order.extend((m_eq + np.flatnonzero(in_stage == k)).tolist())
        perm = np.array(order, dtype=int)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(perm.size)
        # where each nonzero of the permuted matrix comes from in [A.data, G.data]
        A.sort_indices()
        G.sort_indices()
        tA = sp.csc_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr),
                           shape=A.shape)
        tG = sp.csc_matrix((np.arange(A.nnz + 1, A.nnz + G.nnz + 1, dtype=float), G.indices,
                            G.indptr), shape=G.shape)
        tagged = sp.vstack([tA, tG], format="csc")
        Mp = sp.csc_matrix(tagged[perm])
        Mp.sort_indices()
        src = Mp.data.astype(int) - 1
        P = sp.csc_matrix(p.P)
        P.sort_indices()
        h_sp = ca.Sparsity(n, n, P.indptr.tolist(), P.indices.tolist())
        a_sp = ca.Sparsity(m_eq + m_in, n, Mp.indptr.tolist(), Mp.indices.tolist())
        opts = self.settings.conic_options(list(st.nx), list(st.nu), st.ng())
        solver = ca.conic("hpipm_qp", "hpipm", {"h": h_sp, "a": a_sp}, opts)
        return solver, perm, inv, src, _BufferCall(solver), _pattern(p)

    def _update(self, changed: dict[str, np.ndarray]) -> None:
        del changed  # the vectors are passed at every call

    def _apply_time_limit(self, seconds: float) -> None:
        """Direct path: make sure the iteration cap has a measured cost to work from.

        The cap itself is computed at every solve from :attr:`native_time_limit` (see
        :class:`_IterationClock`). When this workspace has not solved yet, one solve of the
        current problem is run now and timed (set-up, not part of any solve's budget; once
        per pattern and process). Plugin path: nothing (its solves run in the guard).
        """
        del seconds
        dm = getattr(self, "_map", None)  # none before the set-up (e.g. a non-convex P)
        if dm is None or dm.clock.measured:
            return
        lb, ub = box_vectors(self.problem)
        if dm.bounds_match(lb, ub):
            dm.solve(self.problem, lb, ub)

    def _solve(self) -> QPSolution:
        if self._map is not None:
            return self._solve_direct()
        p = self.problem
        n = p.n
        P = p.P if sp.issparse(p.P) else sp.csc_matrix(p.P)
        if self._in_order and sp.issparse(p.A):
            a_data, lo, up = p.A.data, p.b, p.b
        else:
            parts = [M.data if sp.issparse(M) else sp.csc_matrix(M).data
                     for M in (p.A, p.G) if M is not None]
            a_data = np.concatenate(parts)[self._src] if parts else np.zeros(0)
            lo = np.concatenate([p.b if p.A is not None else np.zeros(0),
                                 np.full(p.m_ineq, -np.inf)])[self._perm]
            up = np.concatenate([p.b if p.A is not None else np.zeros(0),
                                 p.h if p.G is not None else np.zeros(0)])[self._perm]
        lb, ub = box_vectors(p)
        x, lam, lam_x = self._call(h=P.data, g=p.q, a=a_data, lba=lo, uba=up, lbx=lb, ubx=ub)
        stats = self._call.stats()
        native = stats.get("return_status")
        status = map_status(STATUS_MAP, native)
        if not self._in_order:
            lam = lam[self._inv]
        if not (status.has_iterate and np.all(np.isfinite(x))):
            x = np.full(n, np.nan)
        m_eq = p.m_eq
        info: dict[str, Any] = {}
        if stats.get("t_wall_solver"):
            info["native_solve_time"] = float(stats["t_wall_solver"])
        return QPSolution(
            x=x, z=lam[m_eq:] if p.G is not None else None,
            y=lam[:m_eq] if p.A is not None else None,
            z_box=lam_x if p.lb is not None or p.ub is not None else None,
            status=status, backend=self.name, native_status=str(native),
            iterations=max(int(stats.get("iter_count", 0)), 0), info=info,
        )


    def _solve_direct(self) -> QPSolution:
        t0 = time.perf_counter()
        p = self.problem
        lb, ub = box_vectors(p)
        dm = self._map
        if not dm.bounds_match(lb, ub):  # a bound became (in)finite: a workspace for it
            st = p.stages
            dm = _DirectMap.build(dm.lib, p, st, np.isfinite(lb), np.isfinite(ub),
                                  self.settings, clock=dm.clock)
            if dm is None:
                raise ValidationError("backend 'hpipm': bounds HPIPM cannot take")
            self._map = dm
        iter_max = self.settings.iter_max
        cap = iter_max
        limit = self.native_time_limit
        info: dict[str, Any] = {"hpipm_call": "direct"}
        if limit is not None:
            cap = dm.clock.cap(limit - (time.perf_counter() - t0), iter_max)
            info["hpipm_iteration_cap"] = cap
            if cap == 0:  # not one iteration fits in what is left: no call
                return QPSolution(
                    x=np.full(p.n, np.nan), status=SolverStatus.TIME_LIMIT, backend=self.name,
                    native_status="no HPIPM iteration fits in the time left", info=info,
                )
        x, y, z_box, native, iters = dm.solve(p, lb, ub, cap)
        status = map_status(STATUS_MAP, native)
        native_status = str(native)
        if cap < iter_max and native == 1:  # stopped by the time limit's iteration cap
            status = SolverStatus.TIME_LIMIT
            native_status = f"1 (iteration cap {cap} of the time limit)"
        if not (status.has_iterate and np.all(np.isfinite(x))):
            x = np.full(p.n, np.nan)
        z_box = z_box if p.lb is not None or p.ub is not None else None
        info["hpipm_time"] = float(dm.ws.times[0])
        info["known_residuals"] = dm.residuals(p, lb, ub, x, y, z_box)
        return QPSolution(
            x=x, z=None, y=y, z_box=z_box, status=status, backend=self.name,
            native_status=native_status, iterations=iters, info=info,
        )


class _DirectMap:
    """Where each number of a :class:`StagedQP` goes in HPIPM's stage-wise data, and back.

    Built once per pattern of P and A and per set of finite bounds. P's blocks become the
    stage blocks Q, S, R (its entries that couple two stages, if any, make the map
    inapplicable); each dynamics row ``A_k x_k + B_k u_k + d·x_{k+1,i} = b`` (one entry on
    ``x_{k+1}``, at the row's own index) becomes HPIPM's ``x_{k+1,i} = f(A_k x_k + B_k u_k)
    − f·b`` with ``f = −1/d``; only finite bounds are passed (one-sided ones with HPIPM's
    masks), so no artificial bound is added.
    """

    lib: Any

    @classmethod
    def build(cls, lib: Any, p: StagedQP, st: Any, fin_lb: np.ndarray, fin_ub: np.ndarray,
              settings: HpipmSettings, clock: _IterationClock | None = None
              ) -> _DirectMap | None:
        """The map of this pattern (None: HPIPM's stage form does not apply).

        ``clock``: the measured costs to keep (a workspace rebuilt for other finite bounds
        of the same stages); default a new :class:`_IterationClock`.
        """
        N = st.N
        nx = np.asarray(st.nx, dtype=int)
        nu = np.asarray(st.nu, dtype=int)
        n, m = p.n, p.m_eq
        if nx.sum() + nu.sum() != n or m != nx[1:].sum():
            return None
        # our variables: [x_0 u_0 x_1 u_1 … x_N]
        v_stage = np.empty(n, dtype=int)
        v_kind = np.empty(n, dtype=int)  # 0 state, 1 input
        v_loc = np.empty(n, dtype=int)
        o = 0
        for k in range(N + 1):
            for kind, size in ((0, nx[k]), (1, nu[k])):
                v_stage[o : o + size] = k
                v_kind[o : o + size] = kind
                v_loc[o : o + size] = np.arange(size)
                o += size
        bounded = fin_lb | fin_ub
        nbx = np.array([int(np.sum(bounded[(v_stage == k) & (v_kind == 0)]))
                        for k in range(N + 1)])
        nbu = np.array([int(np.sum(bounded[(v_stage == k) & (v_kind == 1)]))
                        for k in range(N + 1)])
        # staging offsets: A B b Q S R q r lbx ubx lbu ubu and four masks per stage
        sizes = np.zeros((N + 1, 16), dtype=int)
        nx1 = np.append(nx[1:], 0)
        sizes[:, 0] = nx1 * nx
        sizes[:, 1] = nx1 * nu
        sizes[:, 2] = nx1
        sizes[:, 3] = nx * nx
        sizes[:, 4] = nu * nx
        sizes[:, 5] = nu * nu
        sizes[:, 6] = nx
        sizes[:, 7] = nu
        sizes[:, 8] = sizes[:, 9] = sizes[:, 12] = sizes[:, 13] = nbx
        sizes[:, 10] = sizes[:, 11] = sizes[:, 14] = sizes[:, 15] = nbu
        flat = sizes.reshape(-1)
        offsets = np.concatenate([[0], np.cumsum(flat)[:-1]]).reshape(N + 1, 16)
        size = int(flat.sum()) + 1
        # Hessian entries → Q (x, x), R (u, u), S (u row, x column); Sᵀ is implied
        P = p.P.tocsc()
        P.sort_indices()
        prow = P.indices.astype(int)
        pcol = np.repeat(np.arange(n), np.diff(P.indptr))
        if np.any(v_stage[prow] != v_stage[pcol]):
            return None
        k_, rk, ck = v_stage[prow], v_kind[prow], v_kind[pcol]
        rl, cl = v_loc[prow], v_loc[pcol]
        h_dest = np.full(prow.size, -1, dtype=int)
        xx, uu, ux = (rk == 0) & (ck == 0), (rk == 1) & (ck == 1), (rk == 1) & (ck == 0)
        h_dest[xx] = offsets[k_[xx], 3] + rl[xx] + cl[xx] * nx[k_[xx]]
        h_dest[uu] = offsets[k_[uu], 5] + rl[uu] + cl[uu] * nu[k_[uu]]
        h_dest[ux] = offsets[k_[ux], 4] + rl[ux] + cl[ux] * nu[k_[ux]]
        h_sel = np.flatnonzero(h_dest >= 0)
        # dynamics rows in stage order; each needs its diagonal entry on x_{k+1}
        eq_stage = np.asarray(st.eq_stage, dtype=int)
        rows_stage_order = np.concatenate([np.flatnonzero(eq_stage == k) for k in range(N)]
                                          + [np.zeros(0, dtype=int)])
        r_pos = np.empty(m, dtype=int)  # our row → position in stage order
        r_pos[rows_stage_order] = np.arange(m)
        r_loc = r_pos - np.concatenate([[0], np.cumsum(nx[1:])])[eq_stage]
        A = p.A.tocsc()
        A.sort_indices()
        arow = A.indices.astype(int)
        acol = np.repeat(np.arange(n), np.diff(A.indptr))
        ks, kc = eq_stage[arow], v_stage[acol]
        diag = (kc == ks + 1) & (v_kind[acol] == 0) & (v_loc[acol] == r_loc[arow])
        same = kc == ks
        if not np.all(diag | same):
            return None
        if np.bincount(arow[diag], minlength=m).tolist() != [1] * m:
            return None
        diag_sel = np.empty(m, dtype=int)
        diag_sel[r_pos[arow[diag]]] = np.flatnonzero(diag)
        a_sel = np.flatnonzero(same)
        ka, la, ca_, kind_a = ks[a_sel], r_loc[arow[a_sel]], v_loc[acol[a_sel]], \
            v_kind[acol[a_sel]]
        a_dest = np.where(kind_a == 0, offsets[ka, 0], offsets[ka, 1]) + la + ca_ * nx1[ka]
        a_rowpos = r_pos[arow[a_sel]]
        b_dest = offsets[eq_stage[rows_stage_order], 2] + r_loc[rows_stage_order]
        q_dest = np.where(v_kind == 0, offsets[v_stage, 6], offsets[v_stage, 7]) + v_loc
        # bounds: per stage the bounded states, then the bounded inputs (HPIPM's idxb)
        idxbx, idxbu, lam_var = [], [], []
        lb_dest, lb_var, ub_dest, ub_var, mask_dest = [], [], [], [], []
        xoff = np.flatnonzero(np.r_[True, np.diff(v_stage) != 0])  # first variable of stage
        for k in range(N + 1):
            for kind, slot, idx in ((1, 10, idxbu), (0, 8, idxbx)):
                vars_k = np.flatnonzero((v_stage == k) & (v_kind == kind) & bounded)
                idx.extend(v_loc[vars_k].tolist())
                lam_var.extend(vars_k.tolist())
                for i, var in enumerate(vars_k):
                    for has, dest, src, moff in ((fin_lb, lb_dest, lb_var, 4),
                                                 (fin_ub, ub_dest, ub_var, 5)):
                        if has[var]:
                            dest.append(offsets[k, slot + (moff - 4)] + i)
                            src.append(var)
                            mask_dest.append(offsets[k, slot + moff - 4 + 4] + i)
        del xoff
        dm = cls()
        dm.lib = lib
        dm.clock = _IterationClock() if clock is None else clock
        dm.n, dm.m = n, m
        dm.ws = _hpipm_kernel.DirectWorkspace(
            lib, nx, nu, nbx, nbu, np.array(idxbx, dtype=int), np.array(idxbu, dtype=int),
            offsets, size, HPIPM_MODES.index(settings.mode), settings.iter_max,
            (settings.tol, settings.tol, settings.tol, settings.comp_tol),
            settings.blocks(nu, bool(np.all(fin_lb[bounded] & fin_ub[bounded]))),
        )
        dm.ws.stage[np.array(mask_dest, dtype=int)] = 1.0
        dm.h_sel, dm.h_dest = h_sel, h_dest[h_sel]
        dm.a_sel, dm.a_dest, dm.a_rowpos = a_sel, a_dest, a_rowpos
        dm.diag_sel, dm.rows_stage_order, dm.b_dest = diag_sel, rows_stage_order, b_dest
        dm.q_dest = q_dest
        dm.lb_dest, dm.lb_var = np.array(lb_dest, dtype=int), np.array(lb_var, dtype=int)
        dm.ub_dest, dm.ub_var = np.array(ub_dest, dtype=int), np.array(ub_var, dtype=int)
        dm.lam_var = np.array(lam_var, dtype=int)
        dm.fin_lb, dm.fin_ub = fin_lb.copy(), fin_ub.copy()
        dm.fin_bytes = (dm.fin_lb.astype(bool).tobytes(), dm.fin_ub.astype(bool).tobytes())
        dm.pattern = _pattern(p)
        i32 = np.int32
        dm.res_index = [np.ascontiguousarray(a, dtype=i32)
                        for a in (P.indptr, P.indices, A.indptr, A.indices)]
        dm.res_work = np.zeros(n + m)
        dm.res_out = np.zeros(12)
        # the residual check's inputs copied into buffers whose addresses are taken once
        # (``ndarray.ctypes.data`` costs microseconds per access: 14 of them per check were
        # most of its 0.08 ms at N = 50, Nc = 8)
        dm.res_in = [np.zeros(k) for k in (P.nnz, n, A.nnz, m, n, n, n, m, n)]
        ptr = [a.ctypes.data for a in dm.res_index + dm.res_in + [dm.res_work, dm.res_out]]
        pp, pi, ap, ai = ptr[:4]
        pd, q, ad, b, lo, up, x, y, z = ptr[4:13]
        dm.res_args = (n, m, pp, pi, pd, q, ap, ai, ad, b, lo, up, x, y, z, 0, ptr[13], ptr[14])
        dm._stage_map(P.nnz, A.nnz)
        return dm

    def _stage_map(self, nnz_p: int, nnz_a: int) -> None:
        """The C layer's staging map (:class:`_hpipm_kernel.StageMap`) and its buffers."""
        i64 = np.int64
        ws = self.ws
        self.in_bufs = [np.zeros(k) for k in (nnz_p, nnz_a, self.m, self.n, self.n, self.n)]
        self.d_buf, self.y_buf, self.z_buf = np.zeros(self.m), np.zeros(self.m), np.zeros(self.n)
        index = {k: np.ascontiguousarray(getattr(self, k), dtype=i64) for k in (
            "h_sel", "h_dest", "a_sel", "a_dest", "a_rowpos", "diag_sel", "lb_var", "lb_dest",
            "ub_var", "ub_dest", "lam_var", "b_dest", "q_dest")}
        index["rows"] = np.ascontiguousarray(self.rows_stage_order, dtype=i64)
        self._index = index  # kept alive: the map holds their addresses
        arrays = dict(zip(("P", "A", "b", "q", "lb", "ub"), self.in_bufs, strict=True))
        arrays.update(stage=ws.stage, d=self.d_buf, pi=ws.pi, lam=ws.lam, y=self.y_buf,
                      z=self.z_buf)
        smap = _hpipm_kernel.StageMap(
            n=self.n, m=self.m, n_h=index["h_sel"].size, n_a=index["a_sel"].size,
            n_lb=index["lb_var"].size, n_ub=index["ub_var"].size, n_lam=index["lam_var"].size,
            **{k: v.ctypes.data for k, v in {**index, **arrays}.items()},
        )
        self._smap = smap
        self._smap_ptr = ctypes.addressof(smap)

    def residuals(self, p: StagedQP, lb: np.ndarray, ub: np.ndarray, x: np.ndarray,
                  y: np.ndarray, z_box: np.ndarray | None) -> Residuals:
        """:meth:`QPProblem.residuals` of ``(x, y, z_box)``, computed in C on the CSC data.

        The same definitions, tests and scales (this QP has no G); equal to the NumPy
        computation up to the order of floating-point sums (tests/test_nmpc_structured.py).
        """
        bufs = self.res_in
        for buf, v in zip(bufs, (p.P.data, p.q, p.A.data, p.b, lb, ub, x, y), strict=False):
            np.copyto(buf, v)
        args = list(self.res_args)
        if z_box is None:
            args[14] = None
        else:
            np.copyto(bufs[8], z_box)
        args[15] = int(p.lb is not None or p.ub is not None)
        flag = self.lib.hp_residuals(*args)
        o = self.res_out.tolist()
        if flag:
            return Residuals(np.inf, np.inf, np.inf)
        return Residuals(primal=o[0], dual=o[1], gap=o[2], objective=o[3], complementarity=o[4],
                         sign=o[5], z_sign=o[6], primal_scale=o[7], dual_scale=o[8],
                         gap_scale=o[9], data_norm=o[10], q_norm=o[11])

    def same_pattern(self, p: StagedQP) -> bool:
        """Whether ``p`` has the P and A patterns this map was built for."""
        pat = self.pattern
        P, A = p.P, p.A
        if p.G is None and sp.issparse(P) and sp.issparse(A) and P.indptr is pat[0] \
                and P.indices is pat[1] and A.indptr is pat[2] and A.indices is pat[3]:
            return True  # the very index arrays (the NMPC's QPs share them)
        return _same_pattern(pat, p)

    def bounds_match(self, lb: np.ndarray, ub: np.ndarray) -> bool:
        """Whether the finite bounds are those the workspace was built for."""
        return (np.isfinite(lb).tobytes() == self.fin_bytes[0]
                and np.isfinite(ub).tobytes() == self.fin_bytes[1])

    def solve(self, p: StagedQP, lb: np.ndarray, ub: np.ndarray, iter_max: int | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
        """Stage the data, solve; ``(x, y, z_box, HPIPM status, iterations)``.

        ``iter_max``: this solve's iteration cap (None: the settings'). Every solve's costs
        go to :attr:`clock`.
        """
        ws = self.ws
        for buf, v in zip(self.in_bufs, (p.P.data, p.A.data, p.b, p.q, lb, ub), strict=True):
            np.copyto(buf, v)
        lib = self.lib
        lib.hp_stage(self._smap_ptr)  # the scatter of the map, in C (see hp_map_t)
        native, iters = ws.solve(iter_max)
        self.clock.record(float(ws.times[0]), float(ws.times[1]), iters)
        x = ws.x.copy()
        lib.hp_unstage(self._smap_ptr)  # y = −π/d (HPIPM: +π on x_{k+1}; ours: d·y on it)
        return x, self.y_buf.copy(), self.z_buf.copy(), native, iters


class _BufferCall:
    """The conic Function called through ``Function.buffer`` on preallocated nonzero arrays.

    Building CasADi matrices from numpy arrays for every call cost more than HPIPM's own solve
    (measured 2.5 ms of 3.9 ms at N = 50, Nc = N); a buffer reads the arrays in place. One
    buffer serves every call, with its result arrays bound again before each evaluation:
    without that, a second evaluation left the first call's solution in the arrays although
    HPIPM had solved the new data (CasADi 3.8.2, measured; binding again costs a few µs, a
    new buffer per call cost 0.02–0.15 ms).
    """

    def __init__(self, fun: ca.Function) -> None:
        self.fun = fun
        self.args = {fun.name_in(i): np.zeros(fun.nnz_in(i)) for i in range(fun.n_in())}
        self.outs = [np.zeros(fun.nnz_out(i)) for i in range(fun.n_out())]
        self._out = {fun.name_out(i): i for i in range(fun.n_out())}
        self._buf, self._eval = fun.buffer()
        for i in range(fun.n_in()):
            self._buf.set_arg(i, memoryview(self.args[fun.name_in(i)]))
        self._res = [memoryview(arr) for arr in self.outs]
        self._called = False

    def __call__(self, **values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        for name, val in values.items():
            np.copyto(self.args[name], val)
        buf = self._buf
        for i, view in enumerate(self._res):
            buf.set_res(i, view)
        self._eval()
        self._called = True
        o = self._out
        return (self.outs[o["x"]].copy(), self.outs[o["lam_a"]].copy(),
                self.outs[o["lam_x"]].copy())

    def stats(self) -> dict[str, Any]:
        """The statistics of the last call (return status, iterations, times)."""
        return dict(self._buf.stats()) if self._called else {}


def _pattern(p: StagedQP) -> tuple[np.ndarray, ...]:
    """The CSC index arrays of P, A and G (what a cached workspace was built for)."""
    out = []
    for M in (p.P, p.A, p.G):
        if M is None:
            out += [np.zeros(0, int), np.zeros(0, int)]
        else:
            C = M if sp.issparse(M) else sp.csc_matrix(M)
            out += [C.indptr, C.indices]
    return tuple(out)


def _same_pattern(cached: tuple[np.ndarray, ...], p: StagedQP) -> bool:
    return all(a is b or np.array_equal(a, b)
               for a, b in zip(cached, _pattern(p), strict=True))


class _IterationClock:
    """The measured cost of a direct workspace's solves, and the iteration cap of a limit.

    HPIPM has no time limit, but for fixed dimensions its interior-point iteration has a
    nearly fixed cost (one Riccati factorisation and one to three back-substitutions), and
    its iteration count is capped by ``iter_max``, which the C layer sets before each call.
    Every solve is timed in C (``clock_gettime``): the whole call and the interior point
    alone. The cap for a solve with ``s`` seconds left is
    ``min(iter_max, floor((s − f) / c))`` where ``c`` and ``f`` are :data:`COST_SAFETY` times
    the worst cost per iteration (interior point ÷ iterations) and the worst rest of the call
    (staging, condensing, copies) over the last :data:`COST_WINDOW` solves. A solve stopped
    by the cap is ``TIME_LIMIT``; ``0`` iterations left: no call at all.

    Limits: the bound is as good as the last solves' costs predict the next one's. An
    iteration slowed beyond the factor (the process descheduled on a loaded machine, a cache
    flushed) can still end past the limit; the backend's after-call check then flags it
    (``over_time_limit``; an unverified answer becomes ``TIME_LIMIT``) and the native margin
    grows by the overrun, as for every backend with a limit of its own.
    """

    def __init__(self) -> None:
        self.per_iteration: deque[float] = deque(maxlen=COST_WINDOW)
        self.fixed: deque[float] = deque(maxlen=COST_WINDOW)

    @property
    def measured(self) -> bool:
        """Whether a solve was timed."""
        return bool(self.fixed)

    def record(self, call: float, ipm: float, iterations: int) -> None:
        """One solve's seconds: the whole C call, its interior point, and its iterations."""
        if iterations > 0:
            self.per_iteration.append(ipm / iterations)
            self.fixed.append(max(call - ipm, 0.0))
        else:
            self.fixed.append(call)

    def cap(self, seconds: float, iter_max: int) -> int:
        """Iterations allowed in ``seconds``.

        ``iter_max`` when no iteration was timed yet (0 when not even the rest of a call
        fits: the solves so far ended without iterating, e.g. a QP without bounds).
        """
        rest = COST_SAFETY * max(self.fixed, default=0.0)
        per = COST_SAFETY * max(self.per_iteration, default=0.0)
        if not per > 0:  # no iteration timed (or below the clock's resolution)
            return iter_max if seconds >= rest else 0
        room = (seconds - rest) / per
        if not room == room:  # NaN seconds
            return 0
        if room >= iter_max:
            return iter_max
        return math.floor(room) if room >= 1 else 0


#: The fresh state of the last direct-path backend per stage-structure key (a new backend of
#: the same structure starts from it, see :meth:`HpipmBackend.__init__`).
_SEEDS: dict[str, dict[str, Any]] = {}


def _seed_fits(seed: dict[str, Any], p: StagedQP, settings: Any, verify: Any) -> bool:
    """Whether a backend for ``p`` may start from ``seed`` (same structure, data finite)."""
    if seed["problem"].stages is not p.stages:
        return False
    mine = seed["settings"]
    if not (settings is mine or (settings is None and mine == HpipmSettings())
            or settings == mine):
        return False
    theirs = seed["verify"]
    if not (verify is theirs or (verify is None and theirs == VerifySettings())
            or verify == theirs):
        return False
    if p.stages.convex is not True or p.G is not None or not sp.issparse(p.P) \
            or not sp.issparse(p.A):
        return False
    dm = seed["_map"]
    lb, ub = box_vectors(p)
    return dm.same_pattern(p) and dm.bounds_match(lb, ub)


def hpipm_direct_available() -> bool:
    """Whether HPIPM's direct path (the C layer over CasADi's HPIPM library) loads here."""
    return _hpipm_kernel.library() is not None


def hpipm_available() -> bool:
    """Whether CasADi's ``hpipm`` conic plugin loads here."""
    try:
        return bool(ca.has_conic("hpipm"))
    except RuntimeError:
        return False


__all__ = ["STATUS_MAP", "HpipmBackend", "HpipmSettings", "hpipm_available",
           "hpipm_direct_available"]
