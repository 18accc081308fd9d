"""The general OCP: any costs and nonlinear constraints, scaling and scenario trees as one NLP.

Used by :class:`~mpc_casadi.nmpc.NMPCController` whenever a cost object, a nonlinear
constraint, a :class:`~mpc_casadi.core.scaling.Scaling` or a
:class:`~mpc_casadi.nmpc.ScenarioTree` is given (the tracking OCP of :class:`NMPCSettings` alone
keeps the specialised :class:`~mpc_casadi.nmpc.transcription.MultipleShootingOCP` path). The
multiple-shooting NLP in scaled variables is built once in CasADi; IPOPT solves it directly, and
SQP/RTI solve its QP subproblems (sparse, or condensed by eliminating the linearised dynamics)
through the QP layer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.buffers import BufferedCall
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.scaling import Scaling
from mpc_casadi.core.status import IPOPT_STATUS, SolverStatus
from mpc_casadi.nmpc.costs import NonlinearLeastSquares, StageCost, TerminalCost
from mpc_casadi.nmpc.hessian import HessianSettings, convexify
from mpc_casadi.nmpc.multistage import ScenarioTree
from mpc_casadi.nmpc.nonlinear_constraints import PathConstraints, TerminalConstraints
from mpc_casadi.nmpc.transcription import MultipleShootingOCP
from mpc_casadi.qp.problem import QPProblem


@dataclass
class GeneralResult:
    """One solve of the general OCP (nominal scenario's trajectory, unscaled)."""

    Z: np.ndarray
    U: np.ndarray
    eps: np.ndarray
    status: SolverStatus
    iterations: int
    qps: int
    solve_time: float
    residual: float
    converged: bool
    step_norm: float
    objective: float


class GeneralOCP:
    """The NLP ``min J(w; θ) s.t. g_eq(w; θ) = 0, g_in(w; θ) ≤ 0`` of a general NMPC problem.

    ``w`` holds the scaled inputs (one per node of the input tree), and per scenario the scaled
    nodes ``z_1 … z_N``, the soft-output slacks and the soft nonlinear-constraint slacks;
    ``θ = [z_0; r; u_prev; vec(P)]`` with ``P`` the parameter values at the nodes.

    Parameters
    ----------
    ocp
        The controller's :class:`MultipleShootingOCP` (dynamics, weights, bounds, input rows).
    model
        The CasADi :class:`~mpc_casadi.Model` whose symbols the cost and constraint
        expressions use (None: no expressions).
    cost, path, terminal
        Cost terms (None/empty: the settings' tracking cost), path and terminal constraints.
    scaling
        Variable scaling (None: none).
    tree
        Scenario tree (None: the nominal problem).
    hessian
        Hessian choice and convexification of the SQP/RTI subproblems.

    """

    def __init__(
        self,
        ocp: MultipleShootingOCP,
        model: Any,
        cost: tuple[Any, ...] = (),
        path: tuple[PathConstraints, ...] = (),
        terminal: tuple[TerminalConstraints, ...] = (),
        scaling: Scaling | None = None,
        tree: ScenarioTree | None = None,
        hessian: HessianSettings | None = None,
        ipopt_options: dict[str, Any] | None = None,
    ) -> None:
        self.ocp = ocp
        self.hessian = hessian or HessianSettings()
        s = ocp.settings
        self.settings = s
        N, Nc, nz, nu, ny, nx, n_p = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx, ocp.n_p
        self.N, self.Nc, self.nz, self.nu, self.ny, self.nx, self.n_p = N, Nc, nz, nu, ny, nx, n_p
        needs_symbols = bool(cost or path or terminal)
        if needs_symbols and (model is None or not hasattr(model, "rhs")):
            raise ValidationError(
                "cost and constraint expressions need a continuous mpc_casadi.Model (their "
                "symbols are its x, u, p); a DiscreteModel is not supported for them yet"
            )
        self.model = model
        # -- scaling -------------------------------------------------------------------------
        sc = scaling or Scaling()
        sx, su, _, sy = sc.vectors(nx, nu, n_p, ny)
        kind = ocp.dyn.kind
        sd = {"output": sy, "input": su, "none": np.ones(0)}[kind]
        self.sz = np.concatenate([sx, sd])
        self.su = su
        # -- scenarios -----------------------------------------------------------------------
        if tree is None:
            self.scen = [((), 1.0)]
            R, cols, combos = 0, [], np.zeros((1, 0))
        else:
            if n_p == 0:
                raise ValidationError("a scenario tree needs a model with parameters")
            names = getattr(model, "parameter_names", tuple(f"p{i}" for i in range(n_p)))
            cols = tree.columns(tuple(names))
            combos = tree.combinations()
            self.scen = tree.scenarios()
            R = tree.n_robust
        self.R, self.cols, self.combos = R, cols, combos
        S = len(self.scen)
        self.S = S
        keys: dict[tuple[int, tuple[int, ...]], int] = {}
        key_of = np.zeros((S, Nc), dtype=int)
        for j in range(Nc):
            for si, (codes, _) in enumerate(self.scen):
                k = (j, codes[: min(j, R)])
                if k not in keys:
                    keys[k] = len(keys)
                key_of[si, j] = keys[k]
        self.keys = list(keys)
        self.key_of = key_of
        nK = len(keys)
        self.nK = nK
        # -- symbols ---------------------------------------------------------------------------
        exprs = [t.expr for t in (*path, *terminal)]
        for t in cost:
            if isinstance(t, NonlinearLeastSquares):
                exprs += [e for e in (t.residual, t.terminal_residual) if e is not None]
            else:
                exprs.append(t.expr)
        use_sx = ocp.step_fn.is_a("SXFunction") and all(isinstance(e, ca.SX) for e in exprs)
        sym = ca.SX if use_sx else ca.MX
        self._sym = sym
        n_soft = ocp.n_slack
        # nonlinear-constraint functions, and which of their rows depend on u
        if needs_symbols:
            xs, us, ps = model.x, model.u, model.p
        path_fns = []
        for c in path:
            fn = ca.Function("h_path", [xs, us, ps], [c.expr])
            dep_u = np.array([ca.depends_on(c.expr[r], us) for r in range(c.n)], dtype=bool)
            path_fns.append((c, fn, dep_u))
        term_fns = [(c, ca.Function("h_term", [xs, ps], [c.expr])) for c in terminal]
        # slack counts per scenario for the soft nonlinear rows
        n_sig = 0
        for c, _, dep_u in path_fns:
            if c.soft:
                n_sig += int(dep_u.sum()) + c.n * (N - 1) + int((~dep_u).sum())
        for c, _ in term_fns:
            if c.soft:
                n_sig += c.n
        self.n_sig = n_sig
        n_scen = N * nz + n_soft + n_sig
        self.n_scen_vars = n_scen
        nw = nK * nu + S * n_scen
        self.nw = nw
        w = sym.sym("w", nw)
        z0 = sym.sym("z0", nz)
        r = sym.sym("r", ny)
        u_prev = sym.sym("u_prev", nu)
        Pv = sym.sym("P", n_p * (N + 1))
        theta = ca.vertcat(z0, r, u_prev, Pv)
        self.n_theta = theta.shape[0]
        Pm = ca.reshape(Pv, n_p, N + 1)
        Ukeys = [su * w[k * nu : (k + 1) * nu] for k in range(nK)]
        base = nK * nu
        self.iz = np.concatenate([base + si * n_scen + np.arange(N * nz) for si in range(S)]) \
            if N * nz else np.zeros(0, int)
        is_z = np.zeros(nw, dtype=bool)
        is_z[self.iz] = True
        self.iv = np.flatnonzero(~is_z)
        J = 0
        J_gen = 0
        lin_terms = 0
        res_list: list[Any] = []
        w_list: list[np.ndarray] = []
        eq_rows: list[Any] = []
        in_rows: list[Any] = []
        custom = bool(cost)
        step_map = ocp.step_fn.map(N)
        out_map = ocp.dyn.output_p.map(N)
        cidx = ocp.cidx
        for si, (codes, omega) in enumerate(self.scen):
            off = base + si * n_scen
            Zs = ca.horzcat(z0, ca.DM(self.sz) * ca.reshape(w[off : off + N * nz], nz, N))
            eps = w[off + N * nz : off + N * nz + n_soft]
            sig = w[off + N * nz + n_soft : off + n_scen]
            Ps = self._scenario_P_sym(Pm, codes)
            Uint = ca.horzcat(*[Ukeys[key_of[si, int(j)]] for j in cidx])
            defect = (step_map(Zs[:, :N], Uint, Ps[:, :N]) - Zs[:, 1:]) / ca.DM(self.sz)
            eq_rows.append(ca.vec(defect))
            Y = out_map(Zs[:, 1:], Ps[:, 1:])
            # -- cost of the scenario ----------------------------------------------------------
            if not custom:
                res_list.append(ca.vec(Y - ca.repmat(r, 1, N)))
                w_list.append(omega * ocp.Qw.reshape(-1))
                if np.any(ocp.Wx > 0):
                    res_list.append(ca.vec(Zs[:nx, 1:] - ca.repmat(ca.DM(ocp.x_ref), 1, N)))
                    w_list.append(omega * np.tile(ocp.Wx, N))
                if np.any(ocp.Wu > 0):
                    res_list.append(ca.vec(Uint - ca.repmat(ca.DM(ocp.u_ref), 1, N)))
                    w_list.append(omega * np.tile(ocp.Wu, N))
            else:
                for t in cost:
                    J_gen, lin = self._custom_cost(t, omega, Zs, Uint, Ps, r, res_list, w_list,
                                                   J_gen)
                    lin_terms = lin_terms + lin
            if np.any(ocp.Rd > 0):
                Useq = [Ukeys[key_of[si, j]] for j in range(Nc)]
                du = ca.vertcat(Useq[0] - u_prev, *[Useq[j] - Useq[j - 1] for j in range(1, Nc)])
                res_list.append(du)
                w_list.append(omega * np.tile(ocp.Rd, Nc))
            if n_soft:
                lin_terms = lin_terms + omega * ca.dot(ca.DM(ocp.soft_pen), eps)
                res_list.append(eps)
                w_list.append(np.full(n_soft, omega * ocp.soft_quad))
            # -- inequality rows of the scenario ----------------------------------------------
            sb = ocp.state_bounds
            if sb is not None:
                X = Zs[:nx, 1:]
                for i_s in np.flatnonzero(np.isfinite(sb.x_max)):
                    in_rows.append(ca.vec((X[int(i_s), :] - sb.x_max[i_s]) / sx[i_s]))
                for i_s in np.flatnonzero(np.isfinite(sb.x_min)):
                    in_rows.append(ca.vec((sb.x_min[i_s] - X[int(i_s), :]) / sx[i_s]))
            if n_soft:
                soft = ocp.soft
                for rows, sign in ((ocp.soft_up, 1.0), (ocp.soft_lo, -1.0)):
                    for i, j, k in rows:
                        bound = soft.y_max[j] if sign > 0 else soft.y_min[j]
                        in_rows.append(sign * (Y[int(j), int(i)] - bound) - eps[int(k)])
                in_rows.append(-eps)
            k_sig = 0
            for c, fn, dep_u in path_fns:
                for i in range(N + 1):
                    if i == 0:
                        rows = np.flatnonzero(dep_u)
                    elif i < N:
                        rows = np.arange(c.n)
                    else:
                        rows = np.flatnonzero(~dep_u)
                    if rows.size == 0:
                        continue
                    hv = fn(Zs[:nx, i], Uint[:, min(i, N - 1)], Ps[:, i])
                    k_sig = self._constraint_rows(c, hv, rows, sig, k_sig, in_rows)
            for c, fn in term_fns:
                hv = fn(Zs[:nx, N], Ps[:, N])
                k_sig = self._constraint_rows(c, hv, np.arange(c.n), sig, k_sig, in_rows)
            if n_sig:
                in_rows.append(-sig)
                lin_terms = lin_terms + omega * ca.dot(ca.DM(self._sig_pen(path_fns, term_fns)),
                                                       sig)
                res_list.append(sig)
                w_list.append(omega * self._sig_quad(path_fns, term_fns))
        # input rows, once per node of the input tree
        c_in = ocp.constraints
        m = s.steps_per_interval
        parent = {}
        for (j, prefix), k in keys.items():
            if j > 0:
                parent[k] = keys[(j - 1, prefix[: min(j - 1, R)])]
        for (j, _prefix), k in keys.items():
            if j >= s.n_constrained:
                continue
            u = Ukeys[k]
            prev = u_prev if j == 0 else Ukeys[parent[k]]
            scale = 1.0 if j == 0 else float(m)
            for i in range(nu):
                for val, bound, sign in ((u[i], c_in.u_max[i], 1.0), (u[i], c_in.u_min[i], -1.0),
                                         (u[i] - prev[i], c_in.du_max[i] * scale, 1.0),
                                         (u[i] - prev[i], c_in.du_min[i] * scale, -1.0)):
                    if np.isfinite(bound):
                        in_rows.append(sign * (val - bound) / su[i])
        R_all = ca.vertcat(*res_list) if res_list else sym(0, 1)
        Wdiag = np.concatenate(w_list) if w_list else np.zeros(0)
        self._W = Wdiag
        J = 0.5 * ca.dot(ca.DM(Wdiag) * R_all, R_all) + lin_terms + J_gen
        g_eq = ca.vertcat(*eq_rows)
        g_in = ca.vertcat(*in_rows) if in_rows else sym(0, 1)
        self.n_eq, self.n_in = int(g_eq.shape[0]), int(g_in.shape[0])
        g = ca.vertcat(g_eq, g_in)
        self._J_sym, self._g_sym, self._w, self._theta = J, g, w, theta
        self.nlp_fn = ca.Function("ocp_nlp", [w, theta], [J, g], ["w", "theta"], ["J", "g"])
        # -- the QP data: gradient, constraints and their Jacobian, Hessian parts ----------------
        lam = sym.sym("lam", self.n_eq + self.n_in)
        grad = ca.gradient(J, w)
        Jg = ca.jacobian(g, w)
        if self.hessian.kind == "exact":
            H_fix = sym(nw, nw)
            H_cv, _ = ca.hessian(J + ca.dot(lam, g), w)
        else:
            Jr = ca.jacobian(R_all, w)
            H_fix = ca.mtimes(Jr.T, ca.mtimes(ca.diag(ca.DM(Wdiag)), Jr))
            H_cv = ca.hessian(J_gen, w)[0] if custom and not _is_zero(J_gen) else sym(nw, nw)
        self._has_cv = not (isinstance(H_cv, (ca.SX, ca.MX)) and H_cv.nnz() == 0)
        qp_fn = ca.Function("ocp_qp_data", [w, theta, lam], [J, grad, g, Jg, H_fix, H_cv],
                            ["w", "theta", "lam"], ["J", "grad", "g", "Jg", "H_fix", "H_cv"])
        self._qp_call = BufferedCall(qp_fn)
        self._nlp_call = BufferedCall(self.nlp_fn)
        self._ipopt_options = ipopt_options
        self._bounded: Any = None  # the last time-bounded QP backend (its guard is reused)
        self._ipopt = None
        self.lam = np.zeros(self.n_eq + self.n_in)
        self.w: np.ndarray | None = None

    # -- construction helpers --------------------------------------------------------------------
    def _scenario_P_sym(self, Pm: Any, codes: tuple[int, ...]) -> Any:
        if not codes:
            return Pm
        N = self.N
        rows = []
        for ip in range(self.n_p):
            if ip in self.cols:
                c = self.cols.index(ip)
                vals = [float(self.combos[codes[min(i, self.R - 1)], c]) for i in range(N + 1)]
                rows.append(ca.DM(vals).T)
            else:
                rows.append(Pm[ip, :])
        return ca.vertcat(*rows)

    def scenario_P(self, P: np.ndarray, si: int) -> np.ndarray:
        """Numeric parameter values ``(N+1, n_p)`` of scenario ``si`` for node values ``P``."""
        codes = self.scen[si][0]
        out = np.array(P, dtype=float, copy=True)
        for c, ip in enumerate(self.cols):
            for i in range(self.N + 1):
                out[i, ip] = self.combos[codes[min(i, self.R - 1)], c]
        return out

    def _custom_cost(self, t: Any, omega: float, Zs: Any, Uint: Any, Ps: Any, r: Any,
                     res_list: list, w_list: list, J_gen: Any) -> tuple[Any, Any]:
        model, N, nx = self.model, self.N, self.nx
        xs, us, ps = model.x, model.u, model.p
        lin = 0
        if isinstance(t, NonlinearLeastSquares):
            for expr, W, terminal, reference in (
                (t.residual, t.weight, False, t.reference),
                (t.terminal_residual, t.terminal_weight, True, t.terminal_reference),
            ):
                if expr is None:
                    continue
                nr = expr.shape[0]
                ref: Any = 0
                if isinstance(reference, str):
                    if nr != self.ny:
                        raise DimensionError(
                            f"a residual with reference='setpoint' needs {self.ny} rows (one "
                            f"per output), got {nr}"
                        )
                    ref = r
                elif reference is not None:
                    if reference.shape[0] not in (1, nr):
                        raise DimensionError(
                            f"the reference of a {nr}-row residual must have {nr} entries, got "
                            f"{reference.shape[0]}"
                        )
                    ref = ca.DM(np.broadcast_to(reference, (nr,)).copy())
                # W = Lᵀ L: residual L ρ with a diagonal weight 1 keeps the Gauss–Newton form
                L = _psd_factor(W)
                if terminal:
                    fn = ca.Function("nls_e", [xs, ps], [expr])
                    rho = fn(Zs[:nx, N], Ps[:, N]) - ref
                    res_list.append(ca.mtimes(ca.DM(L), rho))
                    w_list.append(np.full(L.shape[0], omega))
                else:
                    fn = ca.Function("nls", [xs, us, ps], [expr])
                    for i in range(N):
                        rho = fn(Zs[:nx, i], Uint[:, i], Ps[:, i]) - ref
                        res_list.append(ca.mtimes(ca.DM(L), rho))
                        w_list.append(np.full(L.shape[0], omega))
        elif isinstance(t, StageCost):
            fn = ca.Function("l_stage", [xs, us, ps], [t.expr])
            J_gen = J_gen + omega * ca.sum2(fn.map(N)(Zs[:nx, :N], Uint, Ps[:, :N]))
        elif isinstance(t, TerminalCost):
            fn = ca.Function("m_term", [xs, ps], [t.expr])
            J_gen = J_gen + omega * fn(Zs[:nx, N], Ps[:, N])
        return J_gen, lin

    @staticmethod
    def _constraint_rows(c: Any, hv: Any, rows: np.ndarray, sig: Any, k_sig: int,
                         in_rows: list) -> int:
        for rr in rows:
            rr = int(rr)
            slack = 0
            if c.soft:
                slack = sig[k_sig]
                k_sig += 1
            if np.isfinite(c.upper[rr]):
                in_rows.append(hv[rr] - c.upper[rr] - slack)
            if np.isfinite(c.lower[rr]):
                in_rows.append(c.lower[rr] - hv[rr] - slack)
        return k_sig

    def _sig_rows(self, path_fns: list, term_fns: list) -> list[tuple[Any, int]]:
        out = []
        N = self.N
        for c, _, dep_u in path_fns:
            if not c.soft:
                continue
            for i in range(N + 1):
                rows = (np.flatnonzero(dep_u) if i == 0 else np.arange(c.n) if i < N
                        else np.flatnonzero(~dep_u))
                out += [(c, int(rr)) for rr in rows]
        for c, _ in term_fns:
            if c.soft:
                out += [(c, rr) for rr in range(c.n)]
        return out

    def _sig_pen(self, path_fns: list, term_fns: list) -> np.ndarray:
        return np.array([c.penalty[rr] for c, rr in self._sig_rows(path_fns, term_fns)])

    def _sig_quad(self, path_fns: list, term_fns: list) -> np.ndarray:
        return np.array([c.quadratic for c, _ in self._sig_rows(path_fns, term_fns)])

    # -- the decision vector ---------------------------------------------------------------------
    def theta(
        self, z0: np.ndarray, r: np.ndarray, u_prev: np.ndarray, P: np.ndarray
    ) -> np.ndarray:
        """The NLP parameter vector."""
        return np.concatenate([z0, r, u_prev, P.reshape(-1)])

    def encode(
        self, Zs: list[np.ndarray], Us: list[np.ndarray], eps: list[np.ndarray]
    ) -> np.ndarray:
        """Scaled ``w`` from per-scenario nodes ``(N+1, nz)``, moves ``(Nc, nu)`` and slacks."""
        nu, N, nz = self.nu, self.N, self.nz
        w = np.zeros(self.nw)
        count = np.zeros(self.nK)
        for si in range(self.S):
            for j in range(self.Nc):
                k = self.key_of[si, j]
                w[k * nu : (k + 1) * nu] += Us[si][j] / self.su
                count[k] += 1
            off = self.nK * nu + si * self.n_scen_vars
            w[off : off + N * nz] = (Zs[si][1:] / self.sz).reshape(-1)
            ns = self.ocp.n_slack
            if ns:
                w[off + N * nz : off + N * nz + ns] = eps[si]
        for k in range(self.nK):
            w[k * nu : (k + 1) * nu] /= max(count[k], 1.0)
        return w

    def decode(self, w: np.ndarray, z0: np.ndarray, si: int = 0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unscaled nodes ``(N+1, nz)``, moves ``(Nc, nu)`` and soft-output slacks of a scenario."""
        nu, N, nz = self.nu, self.N, self.nz
        U = np.array([w[k * nu : (k + 1) * nu] for k in self.key_of[si]]) * self.su
        off = self.nK * nu + si * self.n_scen_vars
        Z = np.vstack([z0, w[off : off + N * nz].reshape(N, nz) * self.sz])
        eps = w[off + N * nz : off + N * nz + self.ocp.n_slack].copy()
        return Z, U, eps

    def initial_guess(self, z0: np.ndarray, U: np.ndarray, P: np.ndarray) -> np.ndarray:
        """``w`` from the moves ``U`` applied in every scenario (nodes simulated)."""
        Zs, Us, eps = [], [], []
        for si in range(self.S):
            Zs.append(self.ocp.simulate(z0, U, self.scenario_P(P, si)))
            Us.append(U)
            eps.append(np.zeros(self.ocp.n_slack))
        return self.encode(Zs, Us, eps)

    def shift(self, z0: np.ndarray, P: np.ndarray) -> None:
        """Shift the stored solution by one interval (every scenario), for the next warm start."""
        if self.w is None:
            return
        Zs, Us, eps = [], [], []
        for si in range(self.S):
            Z, U, e = self.decode(self.w, z0, si)
            Ps = self.scenario_P(P, si)
            last = self.ocp.propagate(Z[-1], U[-1], Ps[-1])
            Zs.append(np.vstack([Z[1:], last]))
            Us.append(np.vstack([U[1:], U[-1:]]))
            eps.append(e)
        self.w = self.encode(Zs, Us, eps)
        self.lam = np.zeros_like(self.lam)

    # -- SQP / RTI ------------------------------------------------------------------------------
    def qp(self, w: np.ndarray, theta: np.ndarray) -> tuple[QPProblem, dict[str, Any]]:
        """The QP subproblem at ``w`` (sparse, or condensed on the non-state variables)."""
        J, grad, g, Jg, H_fix, H_cv = self._qp_call(w, theta, self.lam)
        ne = self.n_eq
        condensed = self.settings.formulation != "sparse" and ne > 0  # "auto": condensed
        H = np.array(H_fix, dtype=float)
        changed = 0
        if self._has_cv:
            if condensed:  # convexified after condensing: the reduced Hessian is what matters
                H = H + np.asarray(H_cv, dtype=float)
            else:
                Hc, changed = convexify(np.array(H_cv, dtype=float), self.hessian)
                H = H + Hc
        H = 0.5 * (H + H.T)
        A, b = Jg[:ne], -g[:ne]
        G, h = Jg[ne:], -g[ne:]
        info: dict[str, Any] = {"J": float(J[0]), "convexified_blocks": changed, "g": g.copy(),
                                "grad": grad.copy()}
        if not condensed:
            qp = QPProblem(H, grad.copy(), G.copy() if G.shape[0] else None,
                           h.copy() if G.shape[0] else None, A.copy() if ne else None,
                           b.copy() if ne else None)
            info["kind"] = "sparse"
            return qp, info
        iz, iv = self.iz, self.iv
        Az = A[:, iz]
        Av = A[:, iv]
        # dz = M dv + m from A_z dz + A_v dv = b (A_z is lower triangular: node order)
        sol = self._forward(Az, np.column_stack([-Av, b]))
        M, mvec = sol[:, :-1], sol[:, -1]
        Hvv, Hvz, Hzz = H[np.ix_(iv, iv)], H[np.ix_(iv, iz)], H[np.ix_(iz, iz)]
        HzzM = Hzz @ M
        Hc = Hvv + Hvz @ M + M.T @ Hvz.T + M.T @ HzzM
        qc = grad[iv] + M.T @ grad[iz] + (Hvz + M.T @ Hzz) @ mvec
        Gc = G[:, iv] + G[:, iz] @ M
        hc = h - G[:, iz] @ mvec
        Hc = 0.5 * (Hc + Hc.T)
        if self._has_cv:
            Hc, changed = convexify(Hc, self.hessian)
            info["convexified_blocks"] = changed
        qp = QPProblem(Hc, qc, Gc if G.shape[0] else None,
                       hc if G.shape[0] else None)
        info.update(kind="condensed", M=M, m=mvec, H=H, grad=grad, Az=Az, G=G)
        return qp, info

    def expand(self, x: np.ndarray, info: dict[str, Any], z_dual: np.ndarray | None,
               y_dual: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The full step ``d`` and the multipliers ``[y; z]`` from a QP solution."""
        zi = np.zeros(self.n_in) if z_dual is None else np.asarray(z_dual, dtype=float)
        if info["kind"] == "sparse":
            ye = np.zeros(self.n_eq) if y_dual is None else np.asarray(y_dual, dtype=float)
            return x, np.concatenate([ye, zi])
        d = np.zeros(self.nw)
        d[self.iv] = x
        d[self.iz] = info["M"] @ x + info["m"]
        ye = np.zeros(self.n_eq)
        if self.hessian.kind == "exact":  # equality multipliers from the node block of the KKT
            rz = (info["H"] @ d + info["grad"])[self.iz]
            if self.n_in:
                rz = rz + info["G"][:, self.iz].T @ zi
            ye = self._backward(info["Az"], -rz)
        return d, np.concatenate([ye, zi])

    def _forward(self, Az: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve ``A_z X = rhs``: ``A_z = −I + (sub-diagonal node blocks)``, per scenario."""
        nz, N = self.nz, self.N
        X = np.empty_like(rhs)
        for si in range(self.S):
            for i in range(N):
                b = si * N + i
                rows = slice(b * nz, (b + 1) * nz)
                if i == 0:
                    X[rows] = -rhs[rows]
                else:
                    prev = slice((b - 1) * nz, b * nz)
                    X[rows] = Az[rows, prev] @ X[prev] - rhs[rows]
        return X

    def _backward(self, Az: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """Solve ``A_zᵀ y = rhs`` (the transpose of :meth:`_forward`)."""
        nz, N = self.nz, self.N
        y = np.empty_like(rhs)
        for si in range(self.S):
            for i in reversed(range(N)):
                b = si * N + i
                rows = slice(b * nz, (b + 1) * nz)
                if i == N - 1:
                    y[rows] = -rhs[rows]
                else:
                    nxt = slice((b + 1) * nz, (b + 2) * nz)
                    y[rows] = Az[nxt, rows].T @ y[nxt] - rhs[rows]
        return y

    def solve_sqp(self, z0: np.ndarray, r: np.ndarray, u_prev: np.ndarray, P: np.ndarray,
                  guess: np.ndarray, backend_name: str, backend_settings: Any, fallback: Any,
                  max_qps: int, tol: float, record: Any = None,
                  budget: float = 0.0) -> GeneralResult:
        """RTI (``max_qps = 1``) or SQP from ``guess``, full steps; the last accepted iterate.

        ``budget``: the wall-clock seconds the QPs of this call share (0: unbounded); each QP
        gets the time left (every backend, see ``QPBackend.set_time_limit``), and the SQP
        stops at its last accepted iterate (``max_iter``) when less than 1 ms is left.
        """
        from mpc_casadi.qp.solvers import make_backend

        t_start = time.perf_counter()
        theta = self.theta(z0, r, u_prev, P)
        w = guess.copy()
        best = None
        status = SolverStatus.NUMERICAL_ERROR
        iters = qps = 0
        t_solve = 0.0
        residual = float("nan")
        step = float("nan")
        converged = False
        for it in range(max_qps):
            left = budget - (time.perf_counter() - t_start)
            if budget > 0 and it > 0 and left <= 1e-3:
                break  # the step budget is spent: the last accepted iterate
            qp, info = self.qp(w, theta)
            backend = make_backend(backend_name, qp, backend_settings)
            if budget > 0:  # a guarded backend takes over the last QP's worker
                backend.set_time_limit(max(left, 1e-3), reuse=self._bounded)
                self._bounded = backend
            sol = backend.solve()
            if record is not None:
                record(backend.problem)
            qps += 1
            iters += sol.iterations
            t_solve += sol.solve_time
            residual = sol.residuals.primal
            status = sol.status
            if not fallback.accepts(sol):
                break
            d, lam = self.expand(sol.x, info, sol.z, sol.y)
            alpha = 1.0 if max_qps == 1 else self._line_search(w, d, lam, theta, info)
            w = w + alpha * d
            self.lam = lam if alpha == 1.0 else self.lam + alpha * (lam - self.lam)
            step = alpha * float(np.max(np.abs(d), initial=0.0))
            best = w.copy()
            if step <= tol:
                converged = True
                break
        if best is not None and max_qps > 1 and not converged and status.has_iterate:
            status = SolverStatus.MAX_ITER
        if best is None:
            return GeneralResult(np.zeros(0), np.zeros(0), np.zeros(0), status, iters, qps,
                                 t_solve, residual, False, step, float("nan"))
        self.w = best
        Z, U, eps = self.decode(best, z0)
        return GeneralResult(Z, U, eps, status, iters, qps, t_solve, residual, converged, step,
                             float("nan"))

    def _measures(self, w: np.ndarray, theta: np.ndarray) -> tuple[float, float]:
        """Cost and infeasibility ``‖g_eq‖₁ + ‖g_in⁺‖₁`` at ``w``."""
        J, g = self._nlp_call(w, theta)
        ne = self.n_eq
        return float(J[0]), float(np.abs(g[:ne]).sum()) + float(np.maximum(g[ne:], 0.0).sum())

    def _line_search(self, w: np.ndarray, d: np.ndarray, lam: np.ndarray, theta: np.ndarray,
                     info: dict[str, Any]) -> float:
        """Backtracking with a filter-type acceptance test (no memory beyond this iterate).

        A trial step ``α d`` is accepted when it reduces the infeasibility
        ``‖g_eq‖₁ + ‖g_in⁺‖₁``, or reduces the cost without raising the infeasibility, or
        satisfies the Armijo condition on the exact L1 merit ``J + μ·infeasibility`` with
        ``μ = 1.5 max |λ|``; the full step when accepted, at least 1/16 of it otherwise.
        """
        g = info["g"]
        ne = self.n_eq
        mu = 1.5 * float(np.max(np.abs(lam), initial=0.0)) + 1e-3
        th0 = float(np.abs(g[:ne]).sum()) + float(np.maximum(g[ne:], 0.0).sum())
        J0 = info["J"]
        phi0 = J0 + mu * th0
        slope = float(info["grad"] @ d) - mu * th0
        noise = 1e-12 * max(1.0, abs(J0))  # rounding near convergence
        gamma = 1e-5
        alpha = 1.0
        while alpha > 1.0 / 16:
            J, th = self._measures(w + alpha * d, theta)
            if (th <= (1 - gamma) * th0 and th0 > noise) or (
                J <= J0 - gamma * th0 - 1e-4 * alpha * max(-slope, 0.0) + noise
                and th <= max(th0, 1e-8) * 1.0 + noise
            ) or (J + mu * th <= phi0 + 1e-4 * alpha * min(slope, 0.0) + noise):
                return alpha
            alpha *= 0.5
        return alpha

    # -- IPOPT ----------------------------------------------------------------------------------
    def _ipopt_solver(self) -> Any:
        if self._ipopt is None:
            s = self.settings
            opts: dict[str, Any] = {
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": min(1e-8, s.tol), "ipopt.max_iter": 200,
                "ipopt.bound_relax_factor": 0.0,
            }
            opts.update(s.ipopt_options or {})
            opts.update(self._ipopt_options or {})
            nlp = {"x": self._w, "p": self._theta, "f": self._J_sym, "g": self._g_sym}
            self._ipopt = ca.nlpsol("ocp_ipopt", "ipopt", nlp, opts)
            self._lbg = np.concatenate([np.zeros(self.n_eq), np.full(self.n_in, -np.inf)])
            self._ubg = np.zeros(self.n_eq + self.n_in)
        return self._ipopt

    def solve_ipopt(self, z0: np.ndarray, r: np.ndarray, u_prev: np.ndarray, P: np.ndarray,
                    guess: np.ndarray) -> GeneralResult:
        """The NLP by IPOPT from ``guess``."""
        solver = self._ipopt_solver()
        theta = self.theta(z0, r, u_prev, P)
        t0 = time.perf_counter()
        sol = solver(x0=guess, p=theta, lbg=self._lbg, ubg=self._ubg,
                     lam_g0=self.lam)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        w = np.asarray(sol["x"]).reshape(-1)
        gval = np.asarray(sol["g"]).reshape(-1)
        viol = float(max(np.max(np.abs(gval[: self.n_eq]), initial=0.0),
                         np.max(gval[self.n_eq :], initial=0.0)))
        native = str(stats.get("return_status", ""))
        status = IPOPT_STATUS.get(native, SolverStatus.UNKNOWN)
        it = int(stats.get("iter_count", 0))
        if not np.all(np.isfinite(w)):
            status = SolverStatus.NUMERICAL_ERROR
        else:
            self.w = w
            self.lam = np.asarray(sol["lam_g"]).reshape(-1)
        Z, U, eps = self.decode(w, z0)
        return GeneralResult(Z, U, eps, status, it, it, elapsed, viol,
                             status is SolverStatus.SOLVED, float("nan"), float(sol["f"]))

    def objective(self, w: np.ndarray, z0: np.ndarray, r: np.ndarray, u_prev: np.ndarray,
                  P: np.ndarray) -> float:
        """The NLP cost at ``w``."""
        return float(self._nlp_call(w, self.theta(z0, r, u_prev, P))[0][0])

    def max_violation(self, w: np.ndarray, z0: np.ndarray, r: np.ndarray, u_prev: np.ndarray,
                      P: np.ndarray) -> float:
        """Largest violation of the NLP's constraints at ``w`` (equalities in scaled units)."""
        g = self._nlp_call(w, self.theta(z0, r, u_prev, P))[1]
        return float(max(np.max(np.abs(g[: self.n_eq]), initial=0.0),
                         np.max(g[self.n_eq :], initial=0.0)))


def _is_zero(expr: Any) -> bool:
    return isinstance(expr, (int, float)) and expr == 0


def _psd_factor(W: np.ndarray) -> np.ndarray:
    """L with LᵀL = W (W PSD): from the eigen-decomposition, rows of zero weight dropped."""
    if np.count_nonzero(W - np.diag(np.diag(W))) == 0:
        d = np.diag(W)
        keep = d > 0
        return np.diag(np.sqrt(d))[keep]
    lam, V = np.linalg.eigh(W)
    keep = lam > 1e-14 * max(1.0, float(lam.max()))
    return (V[:, keep] * np.sqrt(lam[keep])).T


__all__ = ["GeneralOCP", "GeneralResult"]
