"""do-mpc benchmark peer: the Delphin2 tracking NMPC rebuilt in do-mpc from the same CasADi model.

Only the optimizer is wrapped (``DoMPCPeer.solve(x, u_prev, r, d)``): the state and output
disturbance estimate come from the toolkit's controller, so both solve the same problem at the
same point. The problem: discrete model x⁺ = RK4(f, x, u + d) with ``substeps`` RK4 steps per
``dt`` (the same CasADi ``rhs``; an output disturbance instead: x⁺ = RK4(f, x, u), y = g(x) + d),
cost Σ_{k=1..N} q‖y_k − r‖² + Σ_{k=0..N−1} ρ‖Δu_k‖²,
u_min ≤ u_k ≤ u_max and du_min ≤ Δu_k ≤ du_max on every move (Δu via an extra state holding the
previous input), every move free (do-mpc has no control horizon).
"""

from __future__ import annotations

import importlib.util
import time
import warnings
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.quiet import c_stdout_silenced

INSTALL_HINT = "do-mpc is not installed: pip install 'mpc_casadi[bench]' (or pip install do-mpc)"
SETTINGS = (
    "discrete model x⁺ = RK4(f, x, u) (1 step per 0.1 s, the NMPC's own discretisation) plus a "
    "previous-input state for the rate limits; IPOPT via CasADi nlpsol (do-mpc defaults: "
    "tol 1e-8, MUMPS), print_level 0, store_full_solution False; warm start: do-mpc's own "
    "(previous solution as the initial guess); estimator: the NMPC's input-disturbance EKF; "
    "timed: mpc.make_step only"
)


def available() -> bool:
    """Whether do-mpc can be imported."""
    return importlib.util.find_spec("do_mpc") is not None


def version() -> str:
    """The installed do-mpc version."""
    import do_mpc

    return str(do_mpc.__version__)


def rk4_step(model: Any, dt: float, substeps: int) -> ca.Function:
    """x⁺ = RK4 over ``dt`` in ``substeps`` steps of the model's ``rhs``, as a CasADi Function."""
    f = ca.Function("f", [model.x, model.u], [model.rhs])
    x, u = ca.SX.sym("x", model.nx), ca.SX.sym("u", model.nu)
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = f(xk, u)
        k2 = f(xk + h / 2 * k1, u)
        k3 = f(xk + h / 2 * k2, u)
        k4 = f(xk + h * k3, u)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u], [xk])


def _import_quietly() -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # optional-feature warnings (ONNX, opcua, torch)
        import do_mpc
    return do_mpc


class DoMPCPeer:
    """The tracking NMPC as a do-mpc ``MPC`` (IPOPT through CasADi, do-mpc's own warm start).

    Parameters
    ----------
    model
        A :class:`mpc_casadi.core.model.Model` (its ``x``, ``u``, ``rhs``, ``y``).
    dt, N, substeps
        Sampling period, horizon and RK4 steps per period.
    output_weight, du_weight
        q and ρ of the cost (scalars).
    constraints
        :class:`mpc_casadi.core.constraints.InputConstraints` (amplitude and rate, every move).
    disturbance
        ``"input"`` (d added to u in the model) or ``"output"`` (d added to g(x)), as the
        estimator that supplies d.
    ipopt_options
        Extra IPOPT options (``"ipopt.xxx"`` keys).

    """

    def __init__(
        self,
        model: Any,
        dt: float,
        N: int,
        *,
        substeps: int = 1,
        output_weight: float = 1.0,
        du_weight: float = 1.0,
        constraints: Any,
        disturbance: str = "input",
        ipopt_options: dict[str, Any] | None = None,
    ) -> None:
        do_mpc = _import_quietly()
        nx, nu, ny = model.nx, model.nu, model.ny
        F = rk4_step(model, dt, substeps)
        g = ca.Function("g", [model.x], [model.y])
        m = do_mpc.model.Model("discrete", "SX")
        x = m.set_variable("_x", "x", shape=(nx, 1))
        up = m.set_variable("_x", "u_prev", shape=(nu, 1))
        u = m.set_variable("_u", "u", shape=(nu, 1))
        if disturbance not in ("input", "output"):
            raise ValueError(f"disturbance must be 'input' or 'output', got {disturbance!r}")
        nd = nu if disturbance == "input" else ny
        r = m.set_variable("_tvp", "r", shape=(ny, 1))
        d = m.set_variable("_tvp", "d", shape=(nd, 1))
        m.set_rhs("x", F(x, u + d) if disturbance == "input" else F(x, u))
        m.set_rhs("u_prev", u)
        del r, d
        m.setup()
        # After setup, expressions must use the model's own (rebuilt) symbol structures.
        y = g(m.x["x"]) + (m.tvp["d"] if disturbance == "output" else 0)
        err = y - m.tvp["r"]
        u, up = m.u["u"], m.x["u_prev"]
        mpc = do_mpc.controller.MPC(m)
        opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
        opts.update(ipopt_options or {})
        mpc.settings.n_horizon = int(N)
        mpc.settings.t_step = float(dt)
        mpc.settings.store_full_solution = False
        mpc.settings.nlpsol_opts = opts
        stage = float(output_weight) * ca.sumsqr(err)
        # lterm at k = 0 is a constant (x_0 fixed): Σ_{k=0..N-1} l + m(x_N) ≡ Σ_{k=1..N} l.
        mpc.set_objective(lterm=stage, mterm=stage)
        mpc.set_rterm(u=float(du_weight))
        c = constraints
        mpc.bounds["lower", "_u", "u"] = np.asarray(c.u_min, dtype=float)
        mpc.bounds["upper", "_u", "u"] = np.asarray(c.u_max, dtype=float)
        mpc.set_nl_cons("du_max", u - up, ub=np.asarray(c.du_max, dtype=float))
        mpc.set_nl_cons("du_min", up - u, ub=-np.asarray(c.du_min, dtype=float))
        self._tvp = mpc.get_tvp_template()
        self._r = np.zeros(ny)
        self._d = np.zeros(nd)
        self._N = int(N)

        def tvp_fun(_t: float) -> Any:
            for k in range(self._N + 1):
                self._tvp["_tvp", k, "r"] = self._r
                self._tvp["_tvp", k, "d"] = self._d
            return self._tvp

        mpc.set_tvp_fun(tvp_fun)
        with c_stdout_silenced(), warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # do-mpc's numpy calls on CasADi
            mpc.setup()
        self.mpc = mpc
        self.nx, self.nu = nx, nu
        self._started = False
        self.last_status = ""
        self.last_iterations = 0

    def solve(self, x: Any, u_prev: Any, r: Any, d: Any) -> tuple[np.ndarray, float]:
        """One do-mpc ``make_step`` from state ``x`` after input ``u_prev``.

        Returns the first move and the wall time of ``make_step`` [s].
        """
        x = np.asarray(x, dtype=float).reshape(-1)
        u_prev = np.asarray(u_prev, dtype=float).reshape(-1)
        self._r = np.asarray(r, dtype=float).reshape(-1)
        self._d = np.asarray(d, dtype=float).reshape(-1)
        x_full = np.r_[x, u_prev].reshape(-1, 1)
        mpc = self.mpc
        mpc.u0 = u_prev.reshape(-1, 1)
        if not self._started:
            mpc.x0 = x_full
            mpc.set_initial_guess()
            self._started = True
        t0 = time.perf_counter()
        u = mpc.make_step(x_full)
        elapsed = time.perf_counter() - t0
        stats = mpc.solver_stats
        self.last_status = str(stats.get("return_status", ""))
        self.last_iterations = int(stats.get("iter_count", 0))
        return np.asarray(u, dtype=float).reshape(-1), elapsed
