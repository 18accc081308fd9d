"""Benchmark peer: a plain Gauss–Newton RTI written directly on CasADi's HPIPM conic plugin.

Same OCP as the toolkit's NMPC: x⁺ = RK4(f, x, u + d) (the input-disturbance model of the
EKF), cost Σ_{k=1..N} q‖y_k − r‖² + Σ_j ρ‖Δu_j‖², amplitude and rate limits on every move,
moves held after Nc. Stage variables ``[x_k; s_k]`` (s_k: the move held on the previous
interval) and ``u_k`` for k < Nc, written without the toolkit's classes: one CasADi function
for the QP data (H, A sparse; g, bounds), one ``conic("hpipm")`` call per step, then the shift.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np


class HpipmPluginRTI:
    """A minimal RTI controller (``make_step(y, r)``) on the HPIPM plugin, with a given EKF."""

    def __init__(self, model: Any, ekf: Any, dt: float, N: int, Nc: int, q: float,
                 rho: float, limits: Any, u0: np.ndarray) -> None:
        nx, nu = model.nx, model.nu
        f = ca.Function("f", [model.x, model.u], [model.rhs])
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        k1 = f(x, u)
        k2 = f(x + dt / 2 * k1, u)
        k3 = f(x + dt / 2 * k2, u)
        k4 = f(x + dt * k3, u)
        F = ca.Function("F", [x, u], [x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
        g_out = ca.Function("g", [model.x], [model.y])
        ns = nx + nu
        X = [ca.SX.sym(f"x{k}", ns) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", nu) for k in range(Nc)]
        p = ca.SX.sym("p", ns + model.ny + nu)  # [x̂; u_prev], r, d
        r, d = p[ns : ns + model.ny], p[ns + model.ny :]  # p[:ns] = x_0: through the bounds
        w, gap, lin, res = [X[0]], [], [], []
        for k in range(N):
            if k < Nc:
                w.append(U[k])
                move = U[k]
                lin.append(U[k] - X[k][nx:])  # Δu_k
                res.append(np.sqrt(rho) * (U[k] - X[k][nx:]))
            else:
                move = X[k][nx:]
            w.append(X[k + 1])
            gap.append(ca.vertcat(F(X[k][:nx], move + d), move) - X[k + 1])
            res.append(np.sqrt(q) * (g_out(X[k + 1][:nx]) - r))
        wv = ca.vertcat(*w)
        # constraints in HPIPM's order: gap_k then the rate rows of stage k
        rows = []
        for k in range(N):
            rows.append(gap[k])
            if k < Nc:
                rows.append(lin[k])
        cons = ca.vertcat(*rows)
        resv = ca.vertcat(*res)
        J = ca.jacobian(resv, wv)
        H = ca.mtimes(J.T, J)
        A = ca.jacobian(cons, wv)
        self.qp_fn = ca.Function("qp", [wv, p], [H, ca.mtimes(J.T, resv), A, cons])
        nus = [nu if k < Nc else 0 for k in range(N)] + [0]
        self.solver = ca.conic("rti", "hpipm", {"h": H.sparsity(), "a": A.sparsity()},
                               {"error_on_fail": False, "inf": 1e4, "N": N,
                                "nx": [ns] * (N + 1), "nu": nus, "ng": nus,
                                "hpipm": {"mode": "balance", "iter_max": 60}})
        # bounds: x_0 fixed, amplitude limits on the moves, rate rows
        self.n, self.nx, self.nu, self.N, self.Nc, self.ns = wv.numel(), nx, nu, N, Nc, ns
        self.limits, self.ekf = limits, ekf
        self.u = np.asarray(u0, dtype=float).copy()
        self.ix0 = np.arange(ns)
        offs, o = [], ns
        for k in range(N):
            if k < Nc:
                offs.append(o)
                o += nu
            o += ns
        self.iu = np.array(offs, dtype=int)
        self.is_gap = np.concatenate([np.r_[np.ones(ns), np.zeros(nu if k < Nc else 0)]
                                      for k in range(N)]).astype(bool)
        x_init = np.r_[ekf.x_hat, self.u]
        self.w = np.concatenate(self._guess(x_init))
        self.solve_time = 0.0

    def _guess(self, x_init: np.ndarray) -> list[np.ndarray]:
        parts = [x_init]
        for k in range(self.N):
            if k < self.Nc:
                parts.append(self.u.copy())
            parts.append(x_init.copy())
        return parts

    def make_step(self, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        ekf, lim = self.ekf, self.limits
        ekf.correct(np.asarray(y, dtype=float))
        x0 = np.r_[ekf.x_hat, self.u]
        pv = np.r_[x0, r, ekf.d_hat]
        H, g, A, c = self.qp_fn(self.w, pv)
        n = self.n
        lbx, ubx = np.full(n, -np.inf), np.full(n, np.inf)
        lbx[self.ix0] = ubx[self.ix0] = x0 - self.w[self.ix0]
        for o in self.iu:
            lbx[o : o + self.nu] = lim.u_min - self.w[o : o + self.nu]
            ubx[o : o + self.nu] = lim.u_max - self.w[o : o + self.nu]
        c = np.asarray(c).ravel()
        lba, uba = -c.copy(), -c.copy()
        lin = ~self.is_gap
        lba[lin] = np.tile(lim.du_min, self.Nc) - c[lin]
        uba[lin] = np.tile(lim.du_max, self.Nc) - c[lin]
        sol = self.solver(h=H, g=g, a=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        dw = np.asarray(sol["x"]).ravel()
        if self.solver.stats().get("success") and np.all(np.isfinite(dw)):
            self.w = self.w + dw
        u = self.w[self.iu[0] : self.iu[0] + self.nu].copy()
        u = lim.clamp(self.u, u - self.u)
        ekf.predict(u)
        self.u = u
        self._shift()
        return u

    def _shift(self) -> None:
        """Shift the trajectory by one interval (last interval repeated)."""
        w, ns, nu = self.w, self.ns, self.nu
        blocks, o = [], 0
        for k in range(self.N + 1):
            xs = w[o : o + ns]
            o += ns
            us = None
            if k < self.Nc:
                us = w[o : o + nu]
                o += nu
            blocks.append((xs, us))
        xs_new = [b[0] for b in blocks[1:]] + [blocks[-1][0]]
        us_new = [b[1] for b in blocks[1 : self.Nc]] + [blocks[self.Nc - 1][1]]
        parts = []
        for k in range(self.N + 1):
            parts.append(xs_new[k])
            if k < self.Nc:
                parts.append(us_new[k])
        self.w = np.concatenate(parts)
