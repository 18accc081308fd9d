"""The native DAQP backend: statuses, warm start equal to cold, the active set carried over."""

from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("daqp")

from conftest import random_qp

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus as S
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends, make_backend
from mpc_casadi.qp.solvers.daqp_ import EXIT_NAMES, STATUS_MAP, DaqpSettings


def test_registered():
    assert "daqp" in available_backends()


def test_every_exit_flag_is_mapped():
    assert set(STATUS_MAP) == set(EXIT_NAMES)
    assert [f for f, s in STATUS_MAP.items() if s is S.SOLVED] == [1]


def test_infeasible_qp():
    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    p = QPProblem(np.eye(2), np.zeros(2), G, np.array([-1.0, -1.0]))  # x0 ≤ −1 and x0 ≥ 1
    b = make_backend("daqp", p)
    sol = b.solve()
    assert sol.status is S.PRIMAL_INFEASIBLE and sol.native_status == "INFEASIBLE"
    assert np.isnan(sol.x).all()
    b.update(h=np.array([1.0, 1.0]))  # the same workspace recovers once the data is feasible
    assert b.solve().status is S.SOLVED


def test_iteration_limit_is_max_iter():
    p = random_qp(0, n=10, eq=False)
    sol = make_backend("daqp", p, DaqpSettings(iter_limit=1)).solve()
    assert sol.status is S.MAX_ITER and sol.native_status == "ITERLIMIT"


def _sequence(n_steps=40):
    """A slowly moving sequence of QPs with several active constraints (an MPC-like stream)."""
    p = random_qp(3, n=8, eq=False)
    rng = np.random.default_rng(1)
    qs = [p.q + 0.02 * k * rng.standard_normal(p.n) for k in range(n_steps)]
    return p, qs


def test_warm_start_equals_cold_and_saves_iterations():
    p, qs = _sequence()
    warm = make_backend("daqp", p, DaqpSettings(warm_start=True))
    cold = make_backend("daqp", p, DaqpSettings(warm_start=False))
    it_warm = it_cold = 0
    for q in qs:
        warm.update(q=q)
        cold.update(q=q)
        a, b = warm.solve(), cold.solve()
        assert a.status is S.SOLVED and b.status is S.SOLVED
        np.testing.assert_allclose(a.x, b.x, atol=1e-9, rtol=0)
        np.testing.assert_allclose(a.z_box, b.z_box, atol=1e-8, rtol=0)
        it_warm += a.iterations
        it_cold += b.iterations
    assert it_warm < it_cold


def test_reset_warm_start_solves_cold():
    p, qs = _sequence(3)
    b = make_backend("daqp", p)
    b.solve()
    b.update(q=qs[2])
    warm = b.solve()
    b.reset_warm_start()
    cold = b.solve()
    fresh = make_backend("daqp", p.with_data(q=qs[2])).solve()
    assert cold.iterations == fresh.iterations
    np.testing.assert_allclose(warm.x, cold.x, atol=1e-9, rtol=0)


def test_equalities_and_infinite_bounds():
    p = random_qp(4)
    ub = p.ub.copy()
    ub[0] = np.inf
    p2 = p.with_data(ub=ub)
    sol = make_backend("daqp", p2).solve()
    ref = make_backend("qpsolvers:quadprog", p2).solve()
    assert sol.status is S.SOLVED
    np.testing.assert_allclose(sol.x, ref.x, atol=1e-7)
    assert sol.y is not None and sol.z is not None and sol.z_box is not None


@pytest.mark.parametrize(
    ("kw", "bad"), [({"iter_limit": 0}, "iter_limit"), ({"warm_start": 1}, "warm_start"),
                    ({"eps_prox": float("nan")}, "eps_prox"), ({"primal_tol": -1.0}, "primal_tol")]
)
def test_bad_settings(kw, bad):
    with pytest.raises(ValidationError, match=bad):
        DaqpSettings(**kw)


def test_closed_loop_matches_qpsolvers_daqp():
    from mpc_casadi.delphin2.presets import delphin2_controller, tank_simulator
    from mpc_casadi.delphin2.scenarios import AGGRESSIVE
    from mpc_casadi.sim.closed_loop import run_closed_loop

    runs, ctrls = {}, {}
    for name in ("daqp", "qpsolvers:daqp"):
        ctrl = ctrls[name] = delphin2_controller(replace(AGGRESSIVE, backend=name))
        runs[name] = run_closed_loop(ctrl, tank_simulator(seed=0, u0=ctrl.u), [2.5, 0.0], 150)
    active = sum(rec.iterations > 1 for rec in ctrls["daqp"].log)
    np.testing.assert_allclose(runs["daqp"].u, runs["qpsolvers:daqp"].u, atol=1e-8)
    assert active > 10
