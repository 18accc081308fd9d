import numpy as np
import pytest

from mpc_casadi import SolverStatus, ValidationError
from mpc_casadi.core.constraints import InputConstraints, SoftOutputConstraints
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.delphin2.presets import tank_simulator
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.formulation import CondensedFormulation
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.solvers import make_backend
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.sim.closed_loop import run_closed_loop
from mpc_casadi.sim.metrics import step_metrics

PLANT = delphin2_linear(variant="paper").discretize(0.1)
LIMITS = InputConstraints([0.7, 0.7], [10.0, 10.0], [-2.0, -2.0], [2.0, 2.0])
SETTINGS = MPCSettings(Np=50, Nc=8, du_weight=0.5, constrained_moves=None)


def formulation(y_max, penalty=1e4):
    soft = SoftOutputConstraints([-np.inf, -np.inf], [y_max, np.inf], penalty=penalty)
    return CondensedFormulation.build(PLANT, SETTINGS, LIMITS, soft)


def solve(f, x, r, u_prev):
    return make_backend("qpsolvers:quadprog", f.problem(x, r, u_prev)).solve()


def state(depth, speed=0.0):
    """Augmented state of a vehicle sinking at constant ``speed`` (Δz = speed·dt, Δż = 0)."""
    x = np.zeros(8)
    x[0] = speed * 0.1
    x[6] = depth
    return x


def test_inactive_soft_limit_changes_nothing():
    hard = CondensedFormulation.build(PLANT, SETTINGS, LIMITS)
    soft = formulation(y_max=50.0)
    x, r, u = state(0.0), np.array([1.0, 0.0]), np.array([0.7, 0.7])
    a, b = solve(hard, x, r, u), solve(soft, x, r, u)
    np.testing.assert_allclose(soft.delta_u(b.x), a.x, atol=1e-9)
    assert soft.slacks(b.x) == pytest.approx([0.0], abs=1e-12)


def test_exact_penalty_reproduces_the_hard_solution_and_a_small_one_does_not():
    x, r, u = state(0.95, speed=0.02), np.array([1.0, 0.0]), np.array([3.0, 3.0])
    f = formulation(y_max=1.0)
    check = f.penalty_check(x, r, u)
    assert check.feasible
    assert check.required[0] > 0, "the depth limit must be active in this case"
    assert check.exact
    sol = solve(f, x, r, u)
    assert f.slacks(sol.x)[0] == pytest.approx(0.0, abs=1e-9)
    # the same problem with hard output rows: ΔU identical
    hard_rows = ~np.array([lab.startswith("eps") for lab in f.constraints.labels])
    M = f.constraints.M[hard_rows][:, : f.n_du]
    h = f.constraints.gamma(u, x)[hard_rows]
    from mpc_casadi.qp.problem import QPProblem

    q = (f.Fq @ x - f.Rq @ r)[: f.n_du]
    hard = make_backend("qpsolvers:quadprog", QPProblem(f.hard_E, q, M, h)).solve()
    np.testing.assert_allclose(f.delta_u(sol.x), hard.x, atol=1e-7)
    # a penalty below the bound is not exact: the slack is used
    weak = formulation(y_max=1.0, penalty=0.5 * check.required[0])
    assert not weak.penalty_check(x, r, u).exact
    assert weak.slacks(solve(weak, x, r, u).x)[0] > 1e-6


def test_unreachable_limit_keeps_the_qp_feasible_and_inputs_hard():
    # already 0.5 m below a 1.0 m soft ceiling and sinking fast: no input can satisfy it now
    x, r, u = state(1.5, speed=1.0), np.array([1.0, 0.0]), np.array([0.7, 0.7])
    f = formulation(y_max=1.0)
    check = f.penalty_check(x, r, u)
    assert not check.feasible
    # (proxqp is left out: it calls this feasible soft QP infeasible, see PROXQP_FALSE_INFEASIBLE)
    for backend, settings in (
        ("osqp", None),
        ("qpsolvers:quadprog", None),
        ("qpsolvers:daqp", None),
        ("qpsolvers:piqp", None),
    ):
        sol = make_backend(backend, f.problem(x, r, u), settings).solve()
        assert sol.status is SolverStatus.SOLVED, (backend, sol.native_status)
        assert f.slacks(sol.x)[0] > 0.1
        du = f.delta_u(sol.x)
        assert np.all(np.abs(du) <= 2.0 + 1e-6)
        cum = u + np.cumsum(du.reshape(-1, 2), axis=0)
        assert np.all(cum >= 0.7 - 1e-6) and np.all(cum <= 10 + 1e-6)


def test_hildreth_is_slow_but_honest_on_an_unreachable_soft_limit():
    """The dual of the soft problem is ill-conditioned (multipliers ≈ penalty): Hildreth's sweeps
    crawl. It must say so (MAX_ITER), and its iterate still keeps the slack positive."""
    x, r, u = state(1.5, speed=1.0), np.array([1.0, 0.0]), np.array([0.7, 0.7])
    f = formulation(y_max=1.0)
    sol = make_backend("hildreth", f.problem(x, r, u), HildrethSettings(max_iter=2000)).solve()
    ref = make_backend("qpsolvers:quadprog", f.problem(x, r, u)).solve()
    if sol.status is SolverStatus.SOLVED:
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-5)
    else:
        assert sol.status is SolverStatus.MAX_ITER
        assert f.slacks(sol.x)[0] > 0.1


PROXQP_FALSE_INFEASIBLE = (
    "proxsuite 0.8.0 reports PRIMAL_INFEASIBLE on this always-feasible soft-constrained QP from "
    "about step 70 on (cold or warm, penalty 1e2-1e4); the controller then holds"
)


@pytest.mark.parametrize(
    "backend",
    [
        "qpsolvers:quadprog",
        "osqp",
        "qpsolvers:daqp",
        pytest.param(
            "proxqp", marks=pytest.mark.xfail(strict=True, reason=PROXQP_FALSE_INFEASIBLE)
        ),
    ],
)
def test_soft_depth_ceiling_cuts_overshoot_in_closed_loop(backend):
    # Noise-free sensors: with noisy depth the full-horizon ceiling is conservative (the noisy
    # velocity estimate, propagated over 5 s, keeps predictions near the ceiling; see the
    # robustness experiment), which is a property of the setting, not of the penalty.
    runs = {}
    for label, soft in (
        ("free", None),
        ("ceiling", SoftOutputConstraints([-np.inf, -np.inf], [1.05, np.inf])),
    ):
        ctrl = MPCController(
            PLANT,
            MPCSettings(Np=50, Nc=8, du_weight=1.25),
            LIMITS,
            u0=[0.7, 0.7],
            output_constraints=soft,
            backend=backend,
        )
        sim = tank_simulator(seed=2, depth_noise=0.0, pitch_noise_deg=0.0)
        runs[label] = run_closed_loop(ctrl, sim, [1.0, 0.0], 600)
        assert runs[label].limit_violations() == 0
        assert set(runs[label].sources) == {"qp"}
    m_free = step_metrics(runs["free"].t, runs["free"].y_true[:, 0], 0, 1)
    m_ceil = step_metrics(runs["ceiling"].t, runs["ceiling"].y_true[:, 0], 0, 1)
    assert m_free.overshoot_pct > 20  # this tuning overshoots a lot without the limit
    assert m_ceil.overshoot_pct < 0.5 * m_free.overshoot_pct
    assert m_ceil.stable and abs(m_ceil.final_value - 1.0) < 0.03


def test_soft_constraint_validation():
    with pytest.raises(ValidationError, match="penalty"):
        SoftOutputConstraints([0.0], [1.0], penalty=0.0)
    with pytest.raises(ValidationError, match="y_min"):
        SoftOutputConstraints([2.0], [1.0])
    soft = SoftOutputConstraints([-np.inf, -np.inf], [1.0, np.inf])
    with pytest.raises(ValidationError, match="condensed"):
        MPCController(
            PLANT,
            MPCSettings(Np=20, Nc=4, formulation="sparse"),
            LIMITS,
            u0=[0.7, 0.7],
            output_constraints=soft,
            backend="osqp",
        )
    with pytest.raises(ValidationError, match="horizon"):
        CondensedFormulation.build(
            PLANT,
            MPCSettings(Np=10, Nc=2),
            LIMITS,
            SoftOutputConstraints([-np.inf] * 2, [1.0, np.inf], horizon=11),
        )
