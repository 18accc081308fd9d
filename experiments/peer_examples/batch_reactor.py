"""do-mpc's batch bioreactor (economic cost, uncertain parameters), nominal and robust.

Transcribed from the description of do-mpc's ``examples/batch_reactor`` (model, bounds,
objective, uncertainty values, horizon 20 with t_step 1 s); this code is our own. Every
contender controls the same plant (the toolkit's CVODES simulator) with state feedback.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi import InputConstraints
from mpc_casadi.core.model import Model
from mpc_casadi.nmpc import (
    NMPCController,
    NMPCSettings,
    ScenarioTree,
    StageCost,
    TerminalCost,
)
from mpc_casadi.sim.simulator import Simulator

X0 = np.array([1.0, 0.5, 0.0, 120.0])  # biomass, substrate, product [mol/l], volume [m³]
X_MIN = np.array([0.0, -0.01, 0.0, 0.0])
X_MAX = np.array([3.7, np.inf, 3.0, np.inf])
U_MAX = 0.2  # feed flow
P_NOMINAL = np.array([0.5, 200.0])  # yield Y_x, inlet substrate S_in
Y_X_VALUES = [0.5, 0.4, 0.3]
S_IN_VALUES = [200.0, 220.0, 180.0]
CORNERS = [(0.3, 180.0), (0.3, 220.0), (0.5, 180.0), (0.5, 220.0)]
NP, DT = 20, 1.0
RTERM = 1.0  # do-mpc's rterm weight on Δu² (the toolkit's du_weight = 2·RTERM: ½ R̄ Δu²)


def model() -> Model:
    """The bioreactor: Monod/Haldane growth, product formation, fed volume."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 1)
    p = ca.SX.sym("p", 2)
    X_s, S_s, P_s, V_s = x[0], x[1], x[2], x[3]
    Y_x, S_in = p[0], p[1]
    mu_m, K_m, K_i, v_par, Y_p = 0.02, 0.05, 5.0, 0.004, 1.2
    mu_S = mu_m * S_s / (K_m + S_s + S_s**2 / K_i)
    rhs = ca.vertcat(
        mu_S * X_s - u[0] / V_s * X_s,
        -mu_S * X_s / Y_x - v_par * X_s / Y_p + u[0] / V_s * (S_in - S_s),
        v_par * X_s - u[0] / V_s * P_s,
        u[0],
    )
    return Model(x, u, rhs, x, name="batch_reactor", p=p, p_nominal=P_NOMINAL,
                 state_names=("X_s", "S_s", "P_s", "V_s"), input_names=("inp",),
                 output_names=("X_s", "S_s", "P_s", "V_s"), parameter_names=("Y_x", "S_in"))


def toolkit_controller(solver: str, robust: bool) -> NMPCController:
    """The toolkit's economic NMPC (multi-stage with ``robust``)."""
    m = model()
    s = NMPCSettings(Np=NP, dt=DT, solver=solver, du_weight=2.0 * RTERM, output_weight=0.0,
                     substeps=3, max_iter=30, tol=1e-6, formulation="condensed")
    tree = ScenarioTree({"Y_x": Y_X_VALUES, "S_in": S_IN_VALUES}, n_robust=1) if robust else None
    return NMPCController(
        m, s, InputConstraints(u_min=0.0, u_max=U_MAX), x0=X0, u0=[0.0], estimator="state",
        state_bounds=(X_MIN, X_MAX), cost=[StageCost(-m.x[2]), TerminalCost(-m.x[2])],
        scaling="auto", scenarios=tree, record=False,
    )


def dompc_controller(robust: bool) -> Any:
    """do-mpc 5.1.2's MPC of the same problem (its example's settings: radau collocation)."""
    import do_mpc

    dm = do_mpc.model.Model("continuous")
    X_s = dm.set_variable("_x", "X_s")
    S_s = dm.set_variable("_x", "S_s")
    P_s = dm.set_variable("_x", "P_s")
    V_s = dm.set_variable("_x", "V_s")
    inp = dm.set_variable("_u", "inp")
    Y_x = dm.set_variable("_p", "Y_x")
    S_in = dm.set_variable("_p", "S_in")
    mu_m, K_m, K_i, v_par, Y_p = 0.02, 0.05, 5.0, 0.004, 1.2
    mu_S = mu_m * S_s / (K_m + S_s + S_s**2 / K_i)
    dm.set_rhs("X_s", mu_S * X_s - inp / V_s * X_s)
    dm.set_rhs("S_s", -mu_S * X_s / Y_x - v_par * X_s / Y_p + inp / V_s * (S_in - S_s))
    dm.set_rhs("P_s", v_par * X_s - inp / V_s * P_s)
    dm.set_rhs("V_s", inp)
    dm.setup()
    mpc = do_mpc.controller.MPC(dm)
    mpc.settings.n_horizon = NP
    mpc.settings.n_robust = 1 if robust else 0
    mpc.settings.t_step = DT
    mpc.settings.state_discretization = "collocation"
    mpc.settings.collocation_type = "radau"
    mpc.settings.collocation_deg = 2
    mpc.settings.collocation_ni = 2
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    mpc.set_objective(mterm=-P_s, lterm=-P_s)
    mpc.set_rterm(inp=RTERM)
    for i, name in enumerate(("X_s", "S_s", "P_s", "V_s")):
        if np.isfinite(X_MIN[i]):
            mpc.bounds["lower", "_x", name] = X_MIN[i]
        if np.isfinite(X_MAX[i]):
            mpc.bounds["upper", "_x", name] = X_MAX[i]
    mpc.bounds["lower", "_u", "inp"] = 0.0
    mpc.bounds["upper", "_u", "inp"] = U_MAX
    if robust:
        mpc.set_uncertainty_values(Y_x=np.array(Y_X_VALUES), S_in=np.array(S_IN_VALUES))
    else:
        mpc.set_uncertainty_values(Y_x=np.array([P_NOMINAL[0]]),
                                   S_in=np.array([P_NOMINAL[1]]))
    mpc.setup()
    mpc.x0 = X0.reshape(-1, 1)
    mpc.set_initial_guess()
    return mpc


def closed_loop(step, plant_p: np.ndarray, steps: int) -> dict[str, float]:
    """Run ``step(x) -> u`` on the plant at ``plant_p``; objective and violations."""
    sim = Simulator(model(), DT, X0, substeps=1, integrator="cvodes", p=plant_p)
    X = [X0.copy()]
    times = []
    u_prev = np.zeros(1)
    cost = 0.0
    for _ in range(steps):
        t0 = time.process_time()
        u = np.asarray(step(sim.x.copy()), dtype=float).reshape(-1)
        times.append(time.process_time() - t0)
        cost += -sim.x[2] + RTERM * float((u - u_prev) @ (u - u_prev))
        u_prev = u
        sim.advance(u)
        X.append(sim.x.copy())
    X = np.array(X)
    lo = np.where(np.isfinite(X_MIN), X_MIN - X, 0.0)
    hi = np.where(np.isfinite(X_MAX), X - X_MAX, 0.0)
    viol = float(max(lo.max(), hi.max(), 0.0))
    return {"final_product": float(X[-1, 2]), "closed_loop_cost": cost,
            "max_violation": viol, "step_ms": 1e3 * np.array(times)}


def _toolkit_step(ctrl: NMPCController):
    return lambda x: ctrl.make_step(x, np.zeros(4))


def _dompc_step(mpc: Any):
    return lambda x: np.asarray(mpc.make_step(x.reshape(-1, 1))).reshape(-1)


def _have_dompc() -> bool:
    try:
        import do_mpc  # noqa: F401
    except ImportError:
        return False
    return True


def contenders(robust: bool, solvers: tuple[str, ...]) -> dict[str, Any]:
    """Factories of fresh controllers, one per contender."""
    out: dict[str, Any] = {
        f"toolkit-{s}": (lambda s=s: _toolkit_step(toolkit_controller(s, robust)))
        for s in solvers
    }
    if _have_dompc():
        out["do-mpc"] = lambda: _dompc_step(dompc_controller(robust))
    return out


def _rows(example: str, results: dict[str, list[dict[str, Any]]]) -> list[dict[str, Any]]:
    rows = []
    for name, runs in results.items():
        rows.append({
            "example": example,
            "contender": name,
            "objective": float(np.mean([-r["final_product"] for r in runs])),
            "max_violation": float(max(r["max_violation"] for r in runs)),
            "step_ms_median": float(np.median(np.concatenate([r["step_ms"] for r in runs]))),
            "closed_loop_cost": float(np.mean([r["closed_loop_cost"] for r in runs])),
            "plants": len(runs),
        })
    return rows


def run(quick: bool) -> list[dict[str, Any]]:
    """Nominal (plant at the nominal values), nominal and robust controllers at the corners."""
    steps = 60 if quick else 150
    solvers = ("rti", "sqp", "ipopt")
    rows: list[dict[str, Any]] = []
    corners = CORNERS[:2] if quick else CORNERS
    for example, robust, plants in (
        ("batch_reactor", False, [P_NOMINAL]),
        ("batch_reactor_nominal_at_corners", False, [np.array(c) for c in corners]),
        ("batch_reactor_robust", True, [np.array(c) for c in corners]),
    ):
        factories = contenders(robust, solvers)
        results: dict[str, list[dict[str, Any]]] = {k: [] for k in factories}
        for p in plants:  # interleaved: every contender on one plant before the next
            for name, make in factories.items():
                results[name].append(closed_loop(make(), p, steps))
        rows += _rows(example, results)
    return rows


def missing_peer_message() -> str | None:
    """A note when do-mpc is not installed (the peer is then skipped)."""
    if _have_dompc():
        return None
    return ("do-mpc is not installed: the do-mpc contender is skipped "
            "(pip install 'do-mpc==5.1.2', the 'bench' extra of pyproject.toml)")
