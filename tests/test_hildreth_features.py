"""Hildreth beyond the paper: finishing on the active set, over-relaxation, budgets, singular P."""

import numpy as np
import pytest

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus as S
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import _hildreth_kernel, make_backend
from mpc_casadi.qp.solvers.hildreth import HildrethBackend, HildrethSettings
from mpc_casadi.qp.testsets import load_testset


@pytest.fixture(scope="module")
def testset():
    return load_testset()


def _ref(p):
    return make_backend("qpsolvers:quadprog", p).solve()


@pytest.mark.parametrize("use_kernel", [True, False], ids=["compiled", "python"])
def test_finish_is_exact_and_needs_fewer_sweeps(testset, use_kernel, monkeypatch):
    monkeypatch.setattr(HildrethBackend, "use_kernel", use_kernel)
    names = list(testset)[:: 2 if use_kernel else 6]
    it_plain = it_fast = finished = 0
    for name in names:
        p = testset[name]
        plain = HildrethBackend(p, HildrethSettings()).solve()
        fast = HildrethBackend(p, HildrethSettings.fast()).solve()
        ref = _ref(p)
        if ref.status is not S.SOLVED:
            continue
        assert fast.status is S.SOLVED, (name, fast.native_status, fast.residuals)
        np.testing.assert_allclose(fast.x, ref.x, atol=1e-6 * (1 + np.abs(ref.x).max()))
        it_plain += plain.iterations
        it_fast += fast.iterations
        finished += fast.native_status.startswith("finished")
    assert finished >= 3
    assert it_fast < it_plain


def test_finish_compiled_equals_python(testset, monkeypatch):
    for name in list(testset)[:20]:
        out = {}
        for use in (True, False):
            monkeypatch.setattr(HildrethBackend, "use_kernel", use)
            out[use] = HildrethBackend(testset[name], HildrethSettings(finish=True)).solve()
        a, b = out[True], out[False]
        assert a.status is b.status and a.iterations == b.iterations, name
        np.testing.assert_array_equal(a.x, b.x)


@pytest.mark.parametrize("use_kernel", [True, False], ids=["compiled", "python"])
def test_failed_finish_keeps_sweeping(use_kernel, monkeypatch):
    # when no settled set passes the KKT test the answer is the sweeps' own, tried again later
    monkeypatch.setattr(HildrethBackend, "use_kernel", use_kernel)
    p = _active_qp()
    plain = HildrethBackend(p, HildrethSettings()).solve()
    calls = []

    def refuse(self, *args):
        calls.append(args)

    monkeypatch.setattr(HildrethBackend, "_finish", refuse)
    monkeypatch.setattr(_hildreth_kernel.SolveKernel, "finish", refuse)
    never = HildrethBackend(p, HildrethSettings(finish=True)).solve()
    assert never.status is plain.status is S.SOLVED
    assert never.native_status.startswith("converged") and len(calls) >= 1
    np.testing.assert_array_equal(never.x, plain.x)


def _active_qp():
    rng = np.random.default_rng(5)
    n = 8
    M = rng.standard_normal((n, n))
    G = rng.standard_normal((12, n))
    return QPProblem(M @ M.T + 0.1 * np.eye(n), 3 * rng.standard_normal(n), G, 0.1 * rng.random(12))


@pytest.mark.parametrize("omega", [0.7, 1.3, 1.8])
def test_over_relaxation_reaches_the_same_optimum(omega):
    p = _active_qp()
    ref = _ref(p)
    sol = HildrethBackend(p, HildrethSettings(omega=omega)).solve()
    assert sol.status is S.SOLVED
    np.testing.assert_allclose(sol.x, ref.x, atol=1e-6)


def test_omega_one_is_the_paper_step():
    p = _active_qp()
    a = HildrethBackend(p, HildrethSettings.paper()).solve()
    b = HildrethBackend(p, HildrethSettings(max_iter=30, tol=10e-8, warm_start=False, omega=1.0))
    b = b.solve()
    np.testing.assert_array_equal(a.x, b.x)
    assert a.iterations == b.iterations


@pytest.mark.parametrize(
    ("kw", "bad"), [({"omega": 2.0}, "omega"), ({"omega": 0.0}, "omega"),
                    ({"finish": "yes"}, "finish"), ({"finish_after": 0}, "finish_after"),
                    ({"pivot_tol": 0.0}, "pivot_tol")]
)
def test_bad_new_settings(kw, bad):
    with pytest.raises(ValidationError, match=bad):
        HildrethSettings(**kw)


@pytest.mark.parametrize(
    "P", [[[2.0, -2.0], [-2.0, 2.0]], [[1.0, 1.0], [1.0, 1.0 + 1e-14]]], ids=["exact", "rounded"]
)
def test_singular_P_is_refused_naming_the_pivot(P):
    p = QPProblem(np.array(P), np.array([1.0, 0.0]), G=np.eye(2), h=np.ones(2))
    sol = make_backend("hildreth", p).solve()
    assert sol.status is S.INVALID_INPUT
    assert "smallest Cholesky pivot" in sol.native_status and "(row 1)" in sol.native_status


def test_well_conditioned_P_is_accepted():
    p = QPProblem(np.diag([1.0, 1e-6]), np.ones(2), G=np.eye(2), h=np.ones(2))
    assert make_backend("hildreth", p).solve().status is S.SOLVED


def test_known_residuals_equal_recomputed(testset):
    checked = 0
    loose = _active_qp().with_data(h=np.full(12, 100.0))
    G = np.vstack([loose.G, np.zeros((1, loose.n))])  # a zero row, and box and equality rows
    x0 = np.linalg.solve(loose.P, -loose.q)
    boxed = QPProblem(loose.P, loose.q, G, np.append(loose.h, 1e-13), A=np.eye(1, loose.n),
                      b=x0[:1], lb=np.full(loose.n, -50.0), ub=np.full(loose.n, np.inf))
    for p in [*testset.values(), loose, boxed]:
        sol = make_backend("hildreth", p).solve()
        if sol.iterations or sol.status is not S.SOLVED:
            continue
        full = p.residuals(sol.x, sol.z, sol.y, sol.z_box)
        scale = 1 + np.abs(p.q).max() + np.abs(sol.x).max()
        assert sol.residuals.primal == pytest.approx(full.primal, abs=1e-12 * scale)
        assert full.dual <= 1e-12 * scale and full.gap <= 1e-10 * scale**2
        assert sol.objective == pytest.approx(full.objective, rel=1e-12, abs=1e-12)
        checked += 1
    assert checked >= 2


def soft_double_integrator(backend="hildreth", settings=None):
    """A double integrator whose set-point lies above a soft output limit (an ill-posed dual)."""
    from mpc_casadi.core.constraints import InputConstraints, SoftOutputConstraints
    from mpc_casadi.core.linear_model import LinearModel
    from mpc_casadi.linear.controller import MPCController
    from mpc_casadi.linear.settings import MPCSettings

    dt = 0.1
    plant = LinearModel(
        np.array([[1.0, dt], [0.0, 1.0]]), np.array([[dt * dt / 2], [dt]]), np.array([[1.0, 0.0]]),
        dt=dt,
    )
    return MPCController(
        plant, MPCSettings(Np=30, Nc=5, du_weight=0.1),
        InputConstraints([-1.0], [1.0], [-0.5], [0.5]), backend=backend,
        backend_settings=settings, output_constraints=SoftOutputConstraints([-np.inf], [1.0]),
    )


def _loop(ctrl, steps):
    A, B = ctrl.plant.A, ctrl.plant.B
    x = np.zeros(2)
    for _ in range(steps):
        x = A @ x + B @ ctrl.make_step(ctrl.plant.C @ x, np.array([1.2]))
    return ctrl.log


@pytest.mark.parametrize("use_kernel", [True, False], ids=["compiled", "python"])
def test_time_budget_bounds_the_solve_and_is_reported(use_kernel, monkeypatch):
    monkeypatch.setattr(HildrethBackend, "use_kernel", use_kernel)
    budget = 2e-3
    log = _loop(soft_double_integrator(settings=HildrethSettings(time_limit=budget)), 6)
    over = [r for r in log if r.budget_overrun]
    assert over, "the soft double integrator must exhaust a 2 ms budget"
    assert all(r.status is S.TIME_LIMIT and r.source != "qp" for r in over)
    # the budget, not the 20 000-sweep cap, stopped them (wall time itself is load-dependent)
    assert all(0 < r.iterations < HildrethSettings().max_iter for r in over)
    assert all(r.u.shape == (1,) and abs(r.u[0]) <= 1.0 for r in log)


def test_sweep_cap_is_reported_as_budget_overrun():
    log = _loop(soft_double_integrator(settings=HildrethSettings(max_iter=50)), 5)
    assert any(r.budget_overrun and r.status is S.MAX_ITER for r in log)
    log = _loop(soft_double_integrator(backend="daqp"), 5)
    assert not any(r.budget_overrun for r in log)


def test_finish_solves_the_soft_double_integrator_exactly():
    fast = _loop(soft_double_integrator(settings=HildrethSettings.fast()), 15)
    ref = _loop(soft_double_integrator(backend="daqp"), 15)
    assert all(r.status is S.SOLVED for r in fast)
    np.testing.assert_allclose([r.u for r in fast], [r.u for r in ref], atol=1e-6)
