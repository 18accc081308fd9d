"""The full multiple-shooting NLP solved by IPOPT through CasADi ``nlpsol`` (the reference)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.status import IPOPT_STATUS, SolverStatus
from mpc_casadi.nmpc.transcription import MultipleShootingOCP


@dataclass
class NLPResult:
    """One IPOPT solve: nodes, moves, slacks, status and statistics."""

    Z: np.ndarray
    U: np.ndarray
    eps: np.ndarray
    status: SolverStatus
    native_status: str
    iterations: int
    solve_time: float
    constraint_violation: float
    objective: float
    primal_residual: float = float("nan")
    """Largest violation of the constraints and variable bounds over ``1 + ‖(z0, bounds)‖∞``."""
    dual_residual: float = float("nan")
    """‖∇ₓL‖∞ (the KKT stationarity of IPOPT's multipliers) over ``1 + ‖∇f‖∞``."""

    def residuals_ok(self, tol: float) -> bool:
        """The residual check of an NLP answer (never passes on a NaN or infinite residual).

        The scaled primal residual must be at most ``tol``; an answer that did not converge
        (any status but SOLVED) must also pass the scaled stationarity check.
        """
        p, d = self.primal_residual, self.dual_residual
        if not (np.isfinite(p) and p <= tol):
            return False
        if self.status is SolverStatus.SOLVED:
            return True
        return bool(np.isfinite(d) and d <= tol)


class IpoptOCP:
    """The OCP of a :class:`MultipleShootingOCP` as one NLP in ``w = [U; z_1 … z_N; ε]``.

    Parameters ``p = [z_0; r; u_prev; vec(P)]`` (``P`` the model parameters at the nodes).
    The dynamics are equalities, input rows and soft
    output rows inequalities, state bounds and ``ε ≥ 0`` variable bounds; the cost is the same
    as the QP subproblems' (exact Hessian, not Gauss–Newton). Built once; :meth:`solve`
    warm-starts from the given guess. Bounds are not relaxed (``bound_relax_factor = 0``).
    """

    def __init__(self, ocp: MultipleShootingOCP, options: dict[str, Any] | None = None) -> None:
        self.ocp = ocp
        s = ocp.settings
        N, Nc, nz, nu, ny, nx = ocp.N, ocp.Nc, ocp.nz, ocp.nu, ocp.ny, ocp.nx
        ns = ocp.n_slack
        sym = ca.SX if ocp.step_fn.is_a("SXFunction") else ca.MX
        Uv = sym.sym("U", Nc * nu)
        Zv = sym.sym("Z", N * nz)
        Ev = sym.sym("eps", ns)
        z0 = sym.sym("z0", nz)
        r = sym.sym("r", ny)
        u_prev = sym.sym("u_prev", nu)
        Pv = sym.sym("P", ocp.n_p * (N + 1))
        Pm = ca.reshape(Pv, ocp.n_p, N + 1)
        U = ca.reshape(Uv, nu, Nc)
        Z = ca.horzcat(z0, ca.reshape(Zv, nz, N))
        Fm = ocp.step_fn.map(N)
        Uint = ca.horzcat(*[U[:, int(j)] for j in ocp.cidx])
        dyn = Fm(Z[:, :N], Uint, Pm[:, :N]) - Z[:, 1:]
        Y = ocp.dyn.output_p.map(N)(Z[:, 1:], Pm[:, 1:])
        Qw = ca.DM(ocp.Qw.T)
        E = Y - ca.repmat(r, 1, N)
        J = 0.5 * ca.sum1(ca.sum2(Qw * E**2))
        if np.any(ocp.Wx > 0):
            X = Z[:nx, 1:] - ca.repmat(ca.DM(ocp.x_ref), 1, N)
            J += 0.5 * ca.sum1(ca.sum2(ca.repmat(ca.DM(ocp.Wx), 1, N) * X**2))
        du = ca.mtimes(ca.DM(ocp.D), Uv) - ca.vertcat(u_prev, ca.DM.zeros((Nc - 1) * nu))
        J += 0.5 * ca.dot(ca.DM(ocp.Rbar) * du, du)
        if np.any(ocp.Wubar > 0):
            ue = Uv - ca.DM(np.tile(ocp.u_ref, Nc))
            J += 0.5 * ca.dot(ca.DM(ocp.Wubar) * ue, ue)
        g = [ca.vec(dyn)]
        lbg = [np.zeros(N * nz)]
        ubg = [np.zeros(N * nz)]
        if ocp.G_in.shape[0]:
            g.append(ca.mtimes(ca.DM(ocp.G_in), Uv) - ca.mtimes(ca.DM(ocp.Gam_in), u_prev))
            lbg.append(np.full(ocp.G_in.shape[0], -np.inf))
            ubg.append(ocp.h0_in)
        if ns:
            soft = ocp.soft
            J += ca.dot(ca.DM(ocp.soft_pen), Ev) + 0.5 * ocp.soft_quad * ca.dot(Ev, Ev)
            for rows, sign in ((ocp.soft_up, 1.0), (ocp.soft_lo, -1.0)):
                for i, j, k in rows:
                    g.append(sign * Y[int(j), int(i)] - Ev[int(k)])
                    lbg.append(np.array([-np.inf]))
                    ubg.append(np.array([sign * (soft.y_max[j] if sign > 0 else soft.y_min[j])]))
        lbx = np.full(Nc * nu + N * nz + ns, -np.inf)
        ubx = np.full_like(lbx, np.inf)
        sb = ocp.state_bounds
        if sb is not None:
            for i in range(N):
                base = Nc * nu + i * nz
                lbx[base : base + nx] = sb.x_min
                ubx[base : base + nx] = sb.x_max
        if ns:
            lbx[-ns:] = 0.0
        self.lbx, self.ubx = lbx, ubx
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        nlp = {"x": ca.vertcat(Uv, Zv, Ev), "p": ca.vertcat(z0, r, u_prev, Pv), "f": J,
               "g": ca.vertcat(*g)}
        opts: dict[str, Any] = {
            "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
            "ipopt.tol": min(1e-8, s.tol), "ipopt.max_iter": 200,
            # IPOPT relaxes every bound by 1e-8 relative by default (1e-7 N at the 10 N thrust
            # limit, measured); the accuracy reference keeps the limits exact
            "ipopt.bound_relax_factor": 0.0,
            # a NaN at a trial point (outside the model's domain) is IPOPT's to handle by a
            # shorter step; CasADi would print a warning line per evaluation
            "show_eval_warnings": False,
        }
        opts.update(s.ipopt_options or {})
        opts.update(options or {})
        self.solver = ca.nlpsol("nmpc_ipopt", "ipopt", nlp, opts)
        w = nlp["x"]
        lam_g = sym.sym("lam_g", nlp["g"].shape[0])
        lam_x = sym.sym("lam_x", w.shape[0])
        grad_f = ca.gradient(J, w)
        grad_L = grad_f + ca.mtimes(ca.jacobian(nlp["g"], w).T, lam_g) + lam_x
        self._kkt = ca.Function("nmpc_kkt", [w, nlp["p"], lam_g, lam_x], [grad_L, grad_f])
        finite = np.concatenate([self.lbg, self.ubg, lbx, ubx])
        finite = finite[np.isfinite(finite)]
        self._bound_scale = float(np.max(np.abs(finite), initial=0.0))

    def solve(
        self, z0: np.ndarray, r: np.ndarray, u_prev: np.ndarray, Z: np.ndarray, U: np.ndarray,
        eps: np.ndarray, P: np.ndarray | None = None,
    ) -> NLPResult:
        """Solve from the guess ``(Z, U, eps)`` (``Z[0]`` is ignored: the parameter z0 is used).

        ``P``: the model parameters at the nodes ``(N+1, n_p)`` (None: the nominal ones).
        """
        ocp = self.ocp
        P = ocp.P_nominal if P is None else P
        w0 = np.concatenate([U.reshape(-1), Z[1:].reshape(-1), eps])
        t0 = time.perf_counter()
        pv = np.concatenate([z0, r, u_prev, P.reshape(-1)])  # row-major (N+1, n_p): columns
        sol = self.solver(x0=w0, p=pv, lbx=self.lbx,
                          ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        w = np.asarray(sol["x"]).reshape(-1)
        nU = ocp.n_du
        Un = w[:nU].reshape(ocp.Nc, ocp.nu)
        Zn = np.vstack([z0, w[nU : nU + ocp.N * ocp.nz].reshape(ocp.N, ocp.nz)])
        epsn = w[nU + ocp.N * ocp.nz :]
        gval = np.asarray(sol["g"]).reshape(-1)
        viol = float(max(np.max(gval - self.ubg, initial=0.0), np.max(self.lbg - gval,
                                                                       initial=0.0)))
        native = str(stats.get("return_status", ""))
        status = IPOPT_STATUS.get(native, SolverStatus.UNKNOWN)
        with np.errstate(all="ignore"):
            bviol = float(max(np.max(w - self.ubx, initial=0.0), np.max(self.lbx - w,
                                                                          initial=0.0)))
            scale = 1.0 + max(self._bound_scale, float(np.max(np.abs(z0), initial=0.0)))
            primal = max(viol, bviol) / scale
            grad_L, grad_f = self._kkt(w, pv, sol["lam_g"], sol["lam_x"])
            dual = float(np.max(np.abs(np.asarray(grad_L)), initial=0.0)) / (
                1.0 + float(np.max(np.abs(np.asarray(grad_f)), initial=0.0))
            )
        if not np.isfinite(w).all():
            primal = dual = float("inf")
        return NLPResult(Zn, Un, epsn, status, native, int(stats.get("iter_count", 0)),
                         elapsed, viol, float(sol["f"]), primal, dual)
