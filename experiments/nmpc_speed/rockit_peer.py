"""Benchmark peer: the Delphin2 tracking NMPC in rockit, solved by FATROP (when installed).

The same OCP as the toolkit's (and do-mpc's peer): discrete model x⁺ = RK4(f, x, u + d) (one
RK4 step per 0.1 s, the input-disturbance model of the EKF that supplies d), a previous-input
state for the rate limits, cost Σ_{k=1..N} q‖y_k − r‖² + Σ_{k=0..N−1} ρ‖Δu_k‖², amplitude and
rate limits on every move, every move free. rockit transcribes it (multiple shooting) and
CasADi's FATROP plugin solves it; the solve is one ``ocp.to_function`` call per step,
warm-started from the previous solution.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

INSTALL_HINT = "rockit is not installed: pip install rockit-meco (FATROP ships with CasADi)"


def available() -> bool:
    """Whether rockit imports and CasADi has the FATROP plugin."""
    return importlib.util.find_spec("rockit") is not None and ca.has_nlpsol("fatrop")


def version() -> str:
    """The installed rockit version."""
    from importlib.metadata import version as v

    return v("rockit-meco")


class RockitPeer:
    """The OCP in rockit + FATROP; :meth:`solve` as in the do-mpc peer."""

    def __init__(self, model: Any, dt: float, N: int, *, output_weight: float = 1.0,
                 du_weight: float = 1.0, constraints: Any) -> None:
        import rockit

        sys.path.insert(0, str(Path(__file__).parent.parent / "nmpc_delphin2"))
        from dompc_peer import rk4_step

        nx, nu, ny = model.nx, model.nu, model.ny
        F = rk4_step(model, dt, 1)
        g = ca.Function("g", [model.x], [model.y])
        ocp = rockit.Ocp(T=N * dt)
        x = ocp.state(nx)
        up = ocp.state(nu)
        u = ocp.control(nu)
        x0, up0 = ocp.parameter(nx), ocp.parameter(nu)
        r, d = ocp.parameter(ny), ocp.parameter(nu)
        ocp.set_next(x, F(x, u + d))
        ocp.set_next(up, u)
        ocp.subject_to(ocp.at_t0(x) == x0)
        ocp.subject_to(ocp.at_t0(up) == up0)
        c = constraints
        ocp.subject_to(ca.DM(c.u_min) <= (u <= ca.DM(c.u_max)), include_last=False)
        ocp.subject_to(ca.DM(c.du_min) <= (u - up <= ca.DM(c.du_max)), include_last=False)
        e = g(x) - r
        ocp.add_objective(ocp.sum(output_weight * ca.sumsqr(e)))
        ocp.add_objective(ocp.at_tf(output_weight * ca.sumsqr(e)))
        ocp.add_objective(ocp.sum(du_weight * ca.sumsqr(u - up)))
        for par, n in ((x0, nx), (up0, nu), (r, ny), (d, nu)):
            ocp.set_value(par, np.zeros(n))
        ocp.method(rockit.MultipleShooting(N=N))
        ocp.solver("fatrop", {"fatrop": {"print_level": 0, "tol": 1e-8}, "print_time": False,
                              "structure_detection": "auto", "expand": True})
        X, U = ocp.sample(x, grid="control")[1], ocp.sample(u, grid="control-")[1]
        UP = ocp.sample(up, grid="control")[1]
        self.fn = ocp.to_function("rockit_nmpc", [x0, up0, r, d, X, UP, U], [U, X, UP])
        self.N, self.nx, self.nu = N, nx, nu
        self._X = self._U = self._UP = None
        self.last_status = ""

    def solve(self, x: Any, u_prev: Any, r: Any, d: Any) -> tuple[np.ndarray, float]:
        """One solve from state ``x`` after input ``u_prev``; the first move and its wall time."""
        x = np.asarray(x, dtype=float).reshape(-1)
        u_prev = np.asarray(u_prev, dtype=float).reshape(-1)
        if self._X is None:
            self._X = np.tile(x[:, None], (1, self.N + 1))
            self._UP = np.tile(u_prev[:, None], (1, self.N + 1))
            self._U = np.tile(u_prev[:, None], (1, self.N))
        t0 = time.perf_counter()
        U, X, UP = self.fn(x, u_prev, np.asarray(r, float), np.asarray(d, float),
                           self._X, self._UP, self._U)
        elapsed = time.perf_counter() - t0
        U, X, UP = (np.asarray(v, dtype=float) for v in (U, X, UP))
        self._U = np.hstack([U[:, 1:], U[:, -1:]])
        self._X = np.hstack([X[:, 1:], X[:, -1:]])
        self._UP = np.hstack([UP[:, 1:], UP[:, -1:]])
        return U[:, 0].copy(), elapsed
