import numpy as np
import pytest

from mpc_casadi import SolverStatus
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.formulation import CondensedFormulation, SparseFormulation
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.solvers import available_backends, make_backend
from mpc_casadi.qp.solvers.hildreth import HildrethSettings

qpsolvers = pytest.importorskip("qpsolvers")

BACKENDS = available_backends()
# First-order methods are compared at their documented accuracy, the others tightly.
TOL = {"osqp": 1e-4, "casadi:osqp": 1e-3, "qpsolvers:osqp": 1e-3, "qpsolvers:scs": 1e-3}


def tol_for(name):
    return TOL.get(name, 1e-6)


def plant(thruster_lag=True):
    return delphin2_linear(variant="paper", thruster_lag=thruster_lag).discretize(0.1)


LIMITS = InputConstraints([0.7, 0.7], [10.0, 10.0], [-2.0, -2.0], [2.0, 2.0])


def reference(problem):
    """quadprog (exact active set) for strictly convex problems, Clarabel (IPM) otherwise."""
    strictly_convex = np.linalg.eigvalsh(problem.P).min() > 1e-9
    opts = (
        {} if strictly_convex else {"tol_gap_abs": 1e-12, "tol_gap_rel": 1e-12, "tol_feas": 1e-12}
    )
    x = qpsolvers.solve_qp(
        problem.P,
        problem.q,
        problem.G,
        problem.h,
        problem.A,
        problem.b,
        solver="quadprog" if strictly_convex else "clarabel",
        **opts,
    )
    assert x is not None
    return x


KNOWN_UNCONSTRAINED_FAILURES = {
    # qpsolvers' clarabel wrapper raises ProblemError("q has component in the nullspace of P")
    # on problems without constraints; the toolkit reports INVALID_INPUT and the controller holds.
    "qpsolvers:clarabel": "qpsolvers rejects unconstrained problems for clarabel",
}


@pytest.mark.parametrize(
    "backend",
    [
        pytest.param(
            b, marks=pytest.mark.xfail(strict=True, reason=KNOWN_UNCONSTRAINED_FAILURES[b])
        )
        if b in KNOWN_UNCONSTRAINED_FAILURES
        else b
        for b in BACKENDS
    ],
)
def test_unconstrained_first_move_equals_closed_form(backend):
    p = plant()
    s = MPCSettings(Np=50, Nc=8, du_weight=1.25)
    ctrl = MPCController(p, s, None, backend=backend, u0=[1.0, 2.0])
    rng = np.random.default_rng(7)
    x_hat = rng.normal(scale=0.1, size=ctrl.formulation.augmented.nx)
    ctrl.observer.reset(x_hat)
    r = np.array([1.0, 0.05])
    f = ctrl.formulation
    # eq. (11) written out independently of the library's E/Fq/Rq
    E = f.Phi.T @ f.Phi + 1.25 * np.eye(16)
    Rs = np.kron(np.ones(50), r)
    dU = np.linalg.solve(E, f.Phi.T @ Rs - f.Phi.T @ f.F @ x_hat)
    u = ctrl.make_step(y=x_hat[-2:], r=r)
    assert ctrl.log[-1].source == "qp"
    np.testing.assert_allclose(
        u - [1.0, 2.0], dU[:2], atol=tol_for(backend) * (1 + np.abs(dU).max())
    )


def active_problem(constrained_moves=None, Np=50):
    p = plant()
    s = MPCSettings(Np=Np, Nc=8, du_weight=0.2, constrained_moves=constrained_moves)
    f = CondensedFormulation.build(p, s, LIMITS)
    x = np.zeros(f.augmented.nx)  # at rest at the surface; a 3 m step from 5 N thrust saturates
    return f, f.problem(x, np.array([3.0, 0.0]), np.array([5.0, 5.0]))


@pytest.mark.parametrize("backend", BACKENDS)
def test_constrained_solution_matches_reference_with_active_amplitude_and_rate(backend):
    f, prob = active_problem()
    x_ref = reference(prob)
    act = prob.G @ x_ref - prob.h > -1e-7
    labels = np.array(f.constraints.labels)[act]
    assert any("du_max" in lab for lab in labels), "rate bound should be active"
    assert any("u_max" in lab and "du" not in lab for lab in labels), (
        "amplitude bound should be active"
    )
    settings = HildrethSettings.accurate() if backend == "hildreth" else None
    sol = make_backend(backend, prob, settings).solve()
    assert sol.status in (SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE)
    tol = tol_for(backend)
    np.testing.assert_allclose(sol.x, x_ref, atol=tol * 10 * (1 + np.abs(x_ref).max()))
    assert sol.residuals.primal <= tol * 10


def test_hildreth_paper_preset_hits_iteration_cap_honestly():
    _, prob = active_problem()
    sol = make_backend("hildreth", prob, HildrethSettings.paper()).solve()
    x_ref = reference(prob)
    if sol.status is SolverStatus.MAX_ITER:
        assert sol.iterations == 30
    else:  # if it converged within 30 sweeps it must really be the optimum
        np.testing.assert_allclose(sol.x, x_ref, atol=1e-4)
    accurate = make_backend("hildreth", prob, HildrethSettings.accurate()).solve()
    assert accurate.status is SolverStatus.SOLVED
    assert accurate.iterations > 0
    np.testing.assert_allclose(accurate.x, x_ref, atol=1e-6)


# Backends whose method needs a strictly convex P: the sparse problem (singular state cost) must
# come back with an honest failure status, never a fake "solved".
PD_ONLY = {"hildreth", "qpsolvers:quadprog", "casadi:daqp"}
# Backends run at their own (loose) default tolerances through the generic wrappers.
SPARSE_TOL = {"qpsolvers:osqp": 2e-3, "qpsolvers:proxqp": 1e-3, "casadi:osqp": 5e-3, "osqp": 1e-5}


@pytest.mark.parametrize("backend", BACKENDS)
def test_condensed_and_sparse_first_moves_agree(backend):
    p = plant(thruster_lag=False)
    for moves in (None, 1):
        s = MPCSettings(Np=30, Nc=5, du_weight=2.0, constrained_moves=moves)
        cond = CondensedFormulation.build(p, s, LIMITS)
        sparse = SparseFormulation.build(p, s, LIMITS)
        rng = np.random.default_rng(11)
        x = np.concatenate([rng.normal(scale=0.05, size=4), [0.2, 0.01]])
        r, u_prev = np.array([1.0, 0.0]), np.array([2.0, 2.5])
        ref_c = reference(cond.problem(x, r, u_prev))
        ref_s = reference(sparse.problem(x, r, u_prev))
        np.testing.assert_allclose(ref_c, sparse.delta_u(ref_s), atol=1e-7)
        sol = make_backend(backend, sparse.problem(x, r, u_prev)).solve()
        if backend in PD_ONLY:
            assert not sol.status.has_iterate, (backend, sol.status)
            continue
        assert sol.status.has_iterate, (backend, sol.native_status)
        tol = SPARSE_TOL.get(backend, 1e-6)
        np.testing.assert_allclose(sparse.delta_u(sol.x)[:2], ref_c[:2], atol=tol)


def test_sparse_controller_matches_condensed_controller_closed_loop():
    from mpc_casadi.delphin2.presets import tank_simulator
    from mpc_casadi.qp.solvers.proxqp_ import ProxQPSettings
    from mpc_casadi.shell.fallback import FallbackSettings
    from mpc_casadi.sim.closed_loop import run_closed_loop

    # The sparse problem is ill-conditioned (singular state cost, integrators): at ProxQP's 1e-7
    # a verified "solved" still differs by ~1e-3 N after 140 steps, so it is run tight here.
    tight = ProxQPSettings(eps_abs=1e-10, eps_duality_gap_abs=1e-10)
    # An explicit budget (3 s) for this accuracy comparison: the first, cold ProxQP solve of
    # the sparse QP at eps 1e-10 needs 0.12-0.16 s of CPU (18 iterations), measured 0.7-1.1 s of
    # wall-clock at load 12-14 on the shared 2-core machine: more than the default 0.5 s. (The
    # later, warm-started solves take 2-30 ms since the ProxQP warm start was fixed.)
    budget = FallbackSettings(solve_time_periods=30.0)
    results = {}
    for form, backend, settings in (
        ("condensed", "hildreth", HildrethSettings.accurate()),
        ("sparse", "proxqp", tight),
    ):
        s = MPCSettings(Np=40, Nc=5, du_weight=2.0, constrained_moves=None, formulation=form)
        ctrl = MPCController(
            plant(), s, LIMITS, backend=backend, backend_settings=settings, u0=[0.7, 0.7],
            fallback=budget,
        )
        results[form] = run_closed_loop(ctrl, tank_simulator(seed=3), [1.0, 0.0], 150)
        assert set(results[form].sources) == {"qp"}
    assert np.max(results["condensed"].iterations) > 0, "constraints should be active"
    np.testing.assert_allclose(results["condensed"].u, results["sparse"].u, atol=1e-8)
