"""Property tests (hypothesis) of the controller over random tunings, states and disturbances.

For every available QP backend, over random horizons (Np, Nc), input weights, formulations,
initial states and inputs, set-points, constant disturbances, measurement noise, dropouts and
gross glitches, on the linear Delphin2 model: no applied input ever leaves its amplitude or
rate limits, no exception escapes ``make_step``, the controller's input is the applied one, and
every QP answer reported ``SOLVED`` has small residuals — recomputed here independently from the
problem data, including the sign of the inequality multipliers.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpc_casadi.core.status import SolverStatus
from mpc_casadi.delphin2 import delphin2_linear, hover_trim
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.solvers import available_backends
from mpc_casadi.shell.fallback import FallbackSettings

PLANT = delphin2_linear(variant="paper", thruster_lag=False).discretize(0.1)
_, U_TRIM = hover_trim(thruster_lag=False)
LIM = ONBOARD_LIMITS
STEPS = 12
BACKENDS = available_backends()
#: fewer examples for the slow ones (casadi:qrqp takes ~5 ms per solve)
EXAMPLES = {"casadi:qrqp": 10, "casadi:highs": 15, "qpsolvers:clarabel": 15}


def independent_residuals(p, sol) -> tuple[float, float]:
    """Primal violation and stationarity residual of ``sol`` on ``p``, from scratch."""
    x = np.asarray(sol.x, dtype=float)
    viol = [0.0]
    grad = p.P @ x + p.q
    if p.G is not None:
        fin = np.isfinite(p.h)
        if fin.any():
            viol.append(float(np.max(p.G[fin] @ x - p.h[fin])))
        if sol.z is not None:
            z = np.asarray(sol.z, dtype=float)
            grad = grad + p.G.T @ z
            viol.append(float(-np.min(z)))  # a negative multiplier is a dual violation
    if p.A is not None:
        viol.append(float(np.max(np.abs(p.A @ x - p.b))))
        if sol.y is not None:
            grad = grad + p.A.T @ np.asarray(sol.y, dtype=float)
    if p.lb is not None:
        viol.append(float(np.max(np.where(np.isfinite(p.lb), p.lb - x, -np.inf))))
    if p.ub is not None:
        viol.append(float(np.max(np.where(np.isfinite(p.ub), x - p.ub, -np.inf))))
    if sol.z_box is not None:
        grad = grad + np.asarray(sol.z_box, dtype=float)
    return max(viol), float(np.max(np.abs(grad)))


def scale(*vectors) -> float:
    best = 0.0
    for v in vectors:
        if v is not None and np.size(v):
            fin = np.asarray(v)[np.isfinite(v)]
            if fin.size:
                best = max(best, float(np.max(np.abs(fin))))
    return 1.0 + best


@st.composite
def cases(draw):
    Np = draw(st.integers(2, 25))
    Nc = draw(st.integers(1, min(Np, 5)))
    formulation = draw(st.sampled_from(["condensed", "condensed", "sparse"]))
    if formulation == "sparse":
        Np = min(Np, 10)
        Nc = min(Nc, Np)
    return {
        "Np": Np,
        "Nc": Nc,
        "r": draw(st.floats(-1.0, 2.0).map(lambda e: 10.0**e)),
        "constrained_moves": draw(st.sampled_from([None, 1])),
        "formulation": formulation,
        "x0": np.array(
            [
                draw(st.floats(-3.0, 5.0)),
                draw(st.floats(-0.5, 0.5)),
                draw(st.floats(-0.4, 0.4)),
                draw(st.floats(-0.2, 0.2)),
            ]
        ),
        "u0": np.array([draw(st.floats(0.7, 10.0)), draw(st.floats(0.7, 10.0))]),
        "setpoint": np.array([draw(st.floats(-1.0, 6.0)), draw(st.floats(-0.3, 0.3))]),
        "disturbance": draw(st.floats(-4.0, 4.0)),  # N of heave force, e.g. a buoyancy change
        "noise": draw(st.sampled_from([0.0, 0.01, 0.2])),
        "seed": draw(st.integers(0, 2**31 - 1)),
        "onboard_fallback": draw(st.booleans()),
    }


def check_case(backend: str, case: dict) -> None:
    s = MPCSettings(
        case["Np"],
        case["Nc"],
        du_weight=case["r"],
        constrained_moves=case["constrained_moves"],
        formulation=case["formulation"],
    )
    fallback = FallbackSettings.onboard() if case["onboard_fallback"] else None
    ctrl = MPCController(PLANT, s, LIM, backend=backend, u0=case["u0"], fallback=fallback)
    captured = []
    solve = ctrl.backend.solve

    def spy_solve():
        sol = solve()
        captured.append((ctrl.backend.problem, sol))
        return sol

    ctrl.backend.solve = spy_solve
    rng = np.random.default_rng(case["seed"])
    x = case["x0"].copy()
    u_prev = ctrl.u
    d = np.array([0.0, case["disturbance"]])  # enters like a thrust change, in deviation units
    for k in range(STEPS):
        y = PLANT.C @ x + case["noise"] * rng.standard_normal(2)
        # no glitch at k = 0: a glitch as the very first sample is trusted by the observer and
        # can stall ProxQP for minutes; that case is test_validation's
        # test_glitch_as_first_sample_does_not_poison_the_estimate
        draw = rng.random() if k else 1.0
        if draw < 0.1:
            y = np.full(2, np.nan)
        elif draw < 0.15:
            y = y + rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(2, 300)
        u = ctrl.make_step(y, case["setpoint"])  # must never raise
        assert np.all(np.isfinite(u))
        assert np.all(u >= LIM.u_min - 1e-12) and np.all(u <= LIM.u_max + 1e-12), u
        du = u - u_prev
        assert np.all(du >= LIM.du_min - 1e-12) and np.all(du <= LIM.du_max + 1e-12), du
        np.testing.assert_array_equal(ctrl.u, u)
        x = PLANT.A @ x + PLANT.B @ (u - U_TRIM) + PLANT.B @ np.array([0.5, 0.5]) * d[1]
        u_prev = u
    verify = ctrl.backend.verify
    for p, sol in captured:
        if sol.status is not SolverStatus.SOLVED:
            continue
        primal, dual = independent_residuals(p, sol)
        tol_p = verify.primal_tol * scale(p.h, p.b, p.lb, p.ub) * (1 + 1e-9) + 1e-14
        assert primal <= max(tol_p, verify.dual_tol * scale(p.q)), (backend, primal, sol)
        if verify.check_dual:
            assert dual <= verify.dual_tol * scale(p.q) * (1 + 1e-9) + 1e-14, (backend, dual)
    # counters agree with what was logged
    assert sum(ctrl.counters.statuses.values()) == STEPS == len(ctrl.log)


@pytest.mark.parametrize("backend", BACKENDS)
def test_limits_hold_no_exception_and_solved_means_small_residuals(backend):
    @settings(
        max_examples=EXAMPLES.get(backend, 25),
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow],
    )
    @given(case=cases())
    def prop(case):
        check_case(backend, case)

    prop()


@pytest.mark.xfail(
    strict=True,
    reason="ProxQP backend (solvers/proxqp_.py, not the controller): a trivial box QP with "
    "|q| = 1e9 ends at MAX_ITER after 10 000 iterations instead of SOLVED at the bound; at "
    "|q| = 1e11 one solve takes ~47 s on this machine (no time limit), which stalls a 10 Hz loop",
)
def test_proxqp_solves_a_badly_scaled_trivial_box_qp():
    from mpc_casadi.qp.problem import QPProblem
    from mpc_casadi.qp.solvers import make_backend

    if "proxqp" not in BACKENDS:
        pytest.skip("proxqp not installed")
    G = np.vstack([np.eye(4), -np.eye(4)])
    backend = make_backend("proxqp", QPProblem(2 * np.eye(4), np.zeros(4), G, np.ones(8)))
    backend.update(q=np.full(4, 1e9))
    sol = backend.solve()
    assert sol.status is SolverStatus.SOLVED
    np.testing.assert_allclose(sol.x, -1.0, atol=1e-6)
