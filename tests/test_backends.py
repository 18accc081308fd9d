import numpy as np
import pytest
import qpsolvers
from conftest import RES_TOL, X_TOL, random_qp, settings_for

from mpc_casadi.core.errors import BackendNotAvailableError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.qp.crossval import run_crossval, write_csv, write_json
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends, get_backend, make_backend, solve_qp
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.qp.solvers.osqp_ import OSQPSettings
from mpc_casadi.qp.solvers.proxqp_ import ProxQPSettings
from mpc_casadi.qp.testsets import TestSetNotFoundError, load_testset

S = SolverStatus


def reference_x(p: QPProblem) -> np.ndarray:
    """Independent reference: quadprog called directly through qpsolvers."""
    x = qpsolvers.solve_qp(p.P, p.q, p.G, p.h, p.A, p.b, p.lb, p.ub, solver="quadprog")
    assert x is not None
    return x


def rel_err(x: np.ndarray, ref: np.ndarray) -> float:
    return float(np.max(np.abs(x - ref)) / (1.0 + np.max(np.abs(ref))))


def make(name: str, p: QPProblem):
    return make_backend(name, p, settings_for(name))


# -- correctness on random QPs ---------------------------------------------------------------


@pytest.mark.parametrize(
    "kind", [dict(), dict(eq=False), dict(eq=False, box=False), dict(ineq=False, eq=False)]
)
def test_random_qp_matches_reference(backend_name, kind):
    for seed in range(3):
        p = random_qp(seed, **kind)
        ref = reference_x(p)
        sol = make(backend_name, p).solve()
        assert sol.status is S.SOLVED, (seed, sol.native_status, sol.residuals)
        assert rel_err(sol.x, ref) <= X_TOL.get(backend_name, 1e-6)


def test_reference_problem_has_active_constraints():
    p = random_qp(0)
    x = reference_x(p)
    active = np.sum(np.isclose(x, p.lb, atol=1e-8) | np.isclose(x, p.ub, atol=1e-8))
    active += np.sum(np.isclose(p.G @ x, p.h, atol=1e-8))
    assert active >= 2


def test_update_then_solve_equals_fresh_solve(backend_name):
    p = random_qp(1)
    rng = np.random.default_rng(7)
    new = dict(q=p.q + rng.standard_normal(p.n), h=p.h + 0.05, b=-p.b, lb=p.lb - 0.1, ub=p.ub)
    backend = make(backend_name, p)
    backend.solve()
    backend.update(**new)
    updated = backend.solve()
    fresh = make(backend_name, p.with_data(**new)).solve()
    assert updated.status is S.SOLVED and fresh.status is S.SOLVED
    assert rel_err(updated.x, fresh.x) <= 2 * X_TOL.get(backend_name, 1e-6)
    assert rel_err(updated.x, reference_x(p.with_data(**new))) <= X_TOL.get(backend_name, 1e-6)


def test_warm_start_gives_same_answer(backend_name):
    p = random_qp(2, eq=False)
    backend = make(backend_name, p)
    backend.solve()
    backend.update(q=p.q * 1.01)
    warm = backend.solve()
    backend.reset_warm_start()
    cold = backend.solve()
    assert warm.status is S.SOLVED and cold.status is S.SOLVED
    assert rel_err(warm.x, cold.x) <= 2 * X_TOL.get(backend_name, 1e-6)


# -- statuses -------------------------------------------------------------------------------

#: Backends whose native answer on an infeasible QP is not "primal infeasible".
INFEASIBLE_EXCEPTIONS = {
    "casadi:qrqp": S.NUMERICAL_ERROR,  # "Failed to calculate search direction"
}
#: ... and on an unbounded LP, not "dual infeasible".
UNBOUNDED_EXCEPTIONS = {
    "hildreth": S.INVALID_INPUT,  # needs P positive definite
    "qpsolvers:quadprog": S.INVALID_INPUT,  # same
    "casadi:daqp": S.UNKNOWN,  # exit flag 0
    "casadi:qrqp": S.NUMERICAL_ERROR,
    "casadi:proxqp": S.MAX_ITER,
}


def test_infeasible_status(backend_name):
    # x1 + x2 ≥ 5 contradicts the box |x_i| ≤ 1
    p = QPProblem(
        np.eye(2), np.zeros(2), G=np.array([[-1.0, -1.0]]), h=[-5.0], lb=-np.ones(2), ub=np.ones(2)
    )
    sol = make(backend_name, p).solve()
    assert sol.status is INFEASIBLE_EXCEPTIONS.get(backend_name, S.PRIMAL_INFEASIBLE), sol


def test_unbounded_status(backend_name):
    # minimise −x1 with only x2 ≤ 1: x1 → +inf
    p = QPProblem(np.zeros((2, 2)), np.array([-1.0, 0.0]), G=np.array([[0.0, 1.0]]), h=[1.0])
    sol = make(backend_name, p).solve()
    assert sol.status is UNBOUNDED_EXCEPTIONS.get(backend_name, S.DUAL_INFEASIBLE), sol


def test_nonconvex_caught(backend_name):
    p = QPProblem(np.diag([1.0, -1.0]), np.zeros(2), lb=-np.ones(2), ub=np.ones(2))
    sol = make(backend_name, p).solve()
    assert sol.status is S.NONCONVEX
    assert not sol.is_solved


def test_wrong_native_solved_is_downgraded():
    # qpsolvers' osqp at OSQP's loose defaults says "solved"; the toolkit's check disagrees
    p = load_testset(names=["LIPMWALK0"])["LIPMWALK0"]
    sol = make_backend("qpsolvers:osqp", p).solve()
    assert sol.native_status == "solved"
    assert sol.status is S.SOLVED_INACCURATE
    assert "downgraded" in sol.info


# -- Hildreth specifics ---------------------------------------------------------------------


def test_hildreth_zero_rows():
    P, q = np.eye(2), np.array([-2.0, -2.0])
    G = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    ok = make_backend("hildreth", QPProblem(P, q, G=G, h=[-3e-17, 1.0, 0.5])).solve()
    assert ok.status is S.SOLVED
    np.testing.assert_allclose(ok.x, [1.0, 2.0], atol=1e-9)
    assert np.all(np.isfinite(ok.z)) and ok.z[0] == 0.0 and ok.z[2] == 0.0
    bad = make_backend("hildreth", QPProblem(P, q, G=G, h=[-1.0, 1.0, 0.5])).solve()
    assert bad.status is S.PRIMAL_INFEASIBLE
    assert "row 0" in bad.native_status


def test_hildreth_unconstrained_optimum_takes_zero_sweeps():
    p = QPProblem(np.eye(2), np.array([-0.1, 0.1]), lb=-np.ones(2), ub=np.ones(2))
    sol = make_backend("hildreth", p).solve()
    assert sol.status is S.SOLVED and sol.iterations == 0
    np.testing.assert_allclose(sol.x, [0.1, -0.1])


def test_hildreth_iteration_cap():
    p = load_testset(names=["LIPMWALK21"])["LIPMWALK21"]
    sol = make_backend("hildreth", p, HildrethSettings(max_iter=3)).solve()
    assert sol.status is S.MAX_ITER
    assert sol.iterations == 3 and np.all(np.isfinite(sol.x))


def test_hildreth_paper_preset_stops_early_accurate_does_not():
    p = load_testset(names=["WHLIPBAL0"])["WHLIPBAL0"]
    paper = make_backend("hildreth", p, HildrethSettings.paper()).solve()
    accurate = make_backend("hildreth", p, HildrethSettings.accurate()).solve()
    assert paper.native_status.startswith("converged") and paper.iterations < 30
    assert paper.status is S.SOLVED_INACCURATE and paper.residuals.primal > 1e-3
    assert accurate.status is S.SOLVED and accurate.residuals.primal < 1e-8
    assert HildrethSettings.paper() == HildrethSettings(max_iter=30, tol=1e-7, warm_start=False)


def test_hildreth_warm_start_reuses_multipliers():
    p = load_testset(names=["LIPMWALK10"])["LIPMWALK10"]
    backend = make_backend("hildreth", p)
    first = backend.solve()
    again = backend.solve()  # starts at the converged λ: one sweep to confirm
    assert first.is_solved and again.is_solved and first.iterations > 10
    assert again.iterations == 1
    np.testing.assert_allclose(again.x, first.x, atol=1e-10)
    backend.reset_warm_start()
    assert backend.solve().iterations == first.iterations


def test_hildreth_equalities():
    p = random_qp(3)
    rejected = HildrethSettings(equalities="reject")
    with pytest.raises(ValidationError, match="equality"):
        make_backend("hildreth", p, rejected)
    sol = make_backend("hildreth", p).solve()
    assert sol.is_solved and sol.y is not None
    np.testing.assert_allclose(p.A @ sol.x, p.b, atol=1e-8)


# -- registry and settings ------------------------------------------------------------------


def test_registry_names():
    names = available_backends()
    assert names[0] == "hildreth"
    assert {"osqp", "proxqp", "qpsolvers:quadprog", "casadi:qpoases"} <= set(names)
    assert solve_qp(random_qp(0)).backend == "hildreth"


@pytest.mark.parametrize(
    ("name", "hint"), [("gurobi", "hildreth"), ("qpsolvers:nosuch", "pip install qpsolvers")]
)
def test_unknown_backend(name, hint):
    with pytest.raises(BackendNotAvailableError, match=hint) as err:
        get_backend(name)
    assert "osqp" in str(err.value) and isinstance(err.value, ImportError)


@pytest.mark.parametrize(
    ("make_settings", "allowed"),
    [
        (lambda: HildrethSettings(equalities="drop"), "['pairs', 'reject']"),
        (lambda: HildrethSettings(warm_start="yes"), "[True, False]"),
        (lambda: HildrethSettings(max_iter=0), "≥ 1"),
        (lambda: OSQPSettings(algebra="cuda-nope"), "['builtin'"),
        (lambda: ProxQPSettings(eps_abs=-1.0), "> 0"),
    ],
)
def test_bad_settings(make_settings, allowed):
    with pytest.raises(ValidationError) as err:
        make_settings()
    assert allowed in str(err.value)


def test_settings_type_enforced():
    with pytest.raises(ValidationError, match="HildrethSettings"):
        make_backend("hildreth", random_qp(0), OSQPSettings())


# -- the shared test set --------------------------------------------------------------------

SUBSET = ["LIPMWALK0", "LIPMWALK17", "WHLIPBAL0", "WHLIPBAL21"]


def test_testset_subset(backend_name):
    tol = RES_TOL.get(backend_name, 1e-6)
    for name, p in load_testset(names=SUBSET).items():
        sol = make(backend_name, p).solve()
        assert sol.status is S.SOLVED, (name, sol.native_status)
        assert sol.residuals.primal <= tol and sol.residuals.dual <= tol, (name, sol.residuals)


def test_testset_loader(monkeypatch, tmp_path):
    data = load_testset()
    assert len(data) == 60 and list(data)[:2] == ["LIPMWALK0", "LIPMWALK1"]
    assert data["WHLIPBAL3"].n == 50 and data["LIPMWALK3"].m_ineq == 32
    monkeypatch.setenv("MPC_CASADI_QP_TESTSET", str(tmp_path))
    np.savez(tmp_path / "T1.npz", P=np.eye(1), q=[1.0], G=[[1.0]], h=[2.0])
    assert list(load_testset()) == ["T1"]
    with pytest.raises(TestSetNotFoundError, match="MPC_CASADI_QP_TESTSET"):
        load_testset(folder=tmp_path / "missing", names=None)


def test_crossval_harness(tmp_path):
    data = load_testset(names=["LIPMWALK0", "WHLIPBAL0"])
    res = run_crossval(
        data, ["hildreth", "qpsolvers:osqp"], reference="qpsolvers:quadprog", repeats=2
    )
    assert len(res.rows) == 4
    by = {(r.backend, r.problem): r for r in res.rows}
    good = by[("hildreth", "LIPMWALK0")]
    assert all(good.success.values()) is False or good.success[1e-6]
    assert good.success[1e-6] and good.x_error < 1e-8
    loose = by[("qpsolvers:osqp", "LIPMWALK0")]
    assert not loose.success[1e-6] and loose.x_error > 1e-5
    summ = {s.backend: s for s in res.summaries}
    assert summ["hildreth"].success[1e-6] == 2 and summ["hildreth"].agree == 2
    assert summ["qpsolvers:osqp"].success[1e-6] == 0
    assert "hildreth" in res.table()
    assert write_csv(res.rows, tmp_path / "r.csv").read_text().count("\n") == 5
    assert '"summaries"' in write_json(res, tmp_path / "r.json").read_text()
