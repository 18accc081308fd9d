"""Issue 18 at the QP layer: honest statuses, recovery after bad data, bounded solves, fuzz."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mpc_casadi.core.errors import MpcCasadiError
from mpc_casadi.core.status import SolverStatus as S
from mpc_casadi.qp.backend import VerifySettings
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends, backend_info, make_backend

BACKENDS = available_backends()
#: The per-solve budget of these tests (seconds) and the overrun tolerated on a loaded machine
#: (the kill and hand-over of the process guard, a last library iteration).
BUDGET = 0.3
SLACK = 0.25


def base_problem(seed: int = 0, n: int = 4) -> QPProblem:
    """A strictly convex QP with inequalities, one equality and a box (all active sometimes)."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    P = M @ M.T + n * np.eye(n)
    G = rng.standard_normal((3, n))
    return QPProblem(
        P, rng.standard_normal(n), G, np.full(3, 0.5), np.ones((1, n)), np.array([0.2]),
        lb=-np.ones(n), ub=np.ones(n),
    )


def reference(p: QPProblem) -> np.ndarray:
    sol = make_backend("hildreth", p).solve()
    assert sol.status is S.SOLVED
    return sol.x


def budgeted(name: str, p: QPProblem):
    b = make_backend(name, p)
    b.set_time_limit(BUDGET)
    return b


def solve_timed(b):
    t0 = time.perf_counter()
    sol = b.solve()
    return sol, time.perf_counter() - t0


def solve_restored(b, p: QPProblem, timeout: float = 30.0):
    """Solve the restored problem; a guard worker still starting answers TIME_LIMIT quickly."""
    t_end = time.perf_counter() + timeout
    while True:
        sol, wall = solve_timed(b)
        assert wall <= BUDGET + SLACK, (b.name, wall, sol.native_status)
        if not (sol.status is S.TIME_LIMIT and "not ready" in sol.native_status):
            return sol
        assert time.perf_counter() < t_end, f"{b.name}: no worker ready within {timeout} s"


def assert_honest(p: QPProblem, sol) -> None:
    """A SOLVED answer passes the toolkit's residual check recomputed here from scratch."""
    if sol.status is S.SOLVED:
        res = p.residuals(sol.x, sol.z, sol.y, sol.z_box)
        assert not VerifySettings().failures(res, sol.info["h_scale"], 1 + np.abs(p.q).max())
    assert sol.status is not S.NONCONVEX  # every problem here is convex


# -- item 4: a library's "nonconvex" on a convex QP, and recovery from it ----------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_library_nonconvex_claim_on_a_convex_qp_is_not_reported(backend):
    p = QPProblem(np.eye(2), np.array([1e140, 0.0]))
    assert p.is_convex()
    sol, wall = solve_timed(budgeted(backend, p))
    assert sol.status is not S.NONCONVEX, sol.native_status
    assert wall <= BUDGET + SLACK
    if backend == "osqp":  # OSQP says "problem non convex" here: a numerical failure
        assert sol.status is S.NUMERICAL_ERROR
        assert sol.info["unverified_claim"] == "nonconvex"


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b in ("osqp", "casadi:osqp")])
def test_reset_after_a_failure_rebuilds_on_the_restored_data(backend):
    # issue 18: the reset after "nonconvex" used to rebuild OSQP on q = 1e140; every later
    # solve of the restored problem was then MAX_ITER with a wrong x
    p = base_problem()
    b = make_backend(backend, p)
    assert b.solve().status is S.SOLVED
    b.update(q=np.r_[1e140, np.zeros(p.n - 1)])
    assert not b.solve().is_solved
    b.reset_warm_start()
    b.update(q=p.q)
    for _ in range(3):
        sol = b.solve()
        assert sol.status is S.SOLVED
        np.testing.assert_allclose(sol.x, reference(p), atol=1e-5)


def test_linear_controller_recovers_after_thirty_absurd_depth_readings():
    """The closed loop of issue 18 item 4, with the fallback defaults of that report spelt out.

    30 depth readings of 1e6 m make q about 9e6 for 30 steps; OSQP's adapted ρ then stayed tuned
    to that scale and every later QP ended at MAX_ITER with a wrong x, accepted and applied (the
    vehicle ended 1.04 m off; 1.49 m in the report). The backend now rebuilds its workspace when
    the data's scale jumps and after an unverified answer.
    """
    pytest.importorskip("osqp")
    from dataclasses import replace

    from mpc_casadi.delphin2.presets import ONBOARD, delphin2_controller, tank_simulator
    from mpc_casadi.shell.fallback import FallbackSettings
    from mpc_casadi.sim.closed_loop import run_closed_loop

    fb = FallbackSettings(
        max_innovation=1e3, reacquire_after=10, output_min=-1e6, output_max=1e6,
        setpoint_valid_min=-1e6, setpoint_valid_max=1e6,
    )
    ctrl = delphin2_controller(replace(ONBOARD, backend="osqp"), fallback=fb)
    sim = tank_simulator(seed=1, u0=ctrl.u)

    def readings(k, y):
        y = y.copy()
        if 100 <= k < 130:
            y[0] = 1e6  # inside the ±1e6 plausibility range: re-acquired after 10
        return y

    res = run_closed_loop(ctrl, sim, [1.0, 0.0], 400, measurement_filter=readings)
    assert abs(res.y_true[-1, 0] - 1.0) < 0.05, res.y_true[-1, 0]
    assert "max_iter" not in res.statuses[-100:]


# -- item 5: every backend bounded -------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_every_backend_declares_a_bound(backend):
    info = backend_info(backend)[backend]
    assert info["bound"] in ("time", "process")


STALLS = {  # 2-variable QPs with q = 1e140: ProxQP took 101-167 s on these
    "unconstrained": {},
    "box": {"lb": -np.ones(2), "ub": np.ones(2)},
}


@pytest.mark.parametrize("case", list(STALLS))
@pytest.mark.parametrize("backend", BACKENDS)
def test_solve_on_data_that_stalls_a_library_stays_within_the_budget(backend, case):
    p = QPProblem(np.eye(2), np.array([1e140, 0.0]), **STALLS[case])
    b = make_backend(backend, p)
    b.set_time_limit(BUDGET)
    sol, wall = solve_timed(b)
    assert wall <= BUDGET + SLACK, (wall, sol.status, sol.native_status)
    assert_honest(p, sol)
    if sol.status is S.TIME_LIMIT:
        assert np.all(np.isnan(sol.x))


def test_process_guard_kills_a_stalled_solve_and_the_next_problem_is_solved():
    pytest.importorskip("proxsuite")
    p = base_problem(5, n=2)
    x_ref = reference(p)
    b = make_backend("proxqp", p.with_data(G=None, h=None, A=None, b=None))
    b.set_time_limit(BUDGET)
    b.update(q=np.array([1e140, 0.0]))
    sol, wall = solve_timed(b)
    assert sol.status is S.TIME_LIMIT and "process guard" in sol.native_status
    assert wall <= BUDGET + SLACK
    b.update(q=p.q)
    sol = solve_restored(b, p)
    fresh = make_backend("proxqp", b.problem).solve()
    assert sol.status is S.SOLVED
    np.testing.assert_allclose(sol.x, fresh.x, atol=1e-6)
    del x_ref


def test_time_limit_none_returns_to_in_process_solves():
    pytest.importorskip("proxsuite")
    p = base_problem(2)
    b = make_backend("proxqp", p)
    b.set_time_limit(BUDGET)
    assert b.solve().status is S.SOLVED
    b.set_time_limit(None)
    assert b._guard is None
    sol = b.solve()
    assert sol.status is S.SOLVED
    np.testing.assert_allclose(sol.x, reference(p), atol=1e-5)


# -- garbage fuzz and recovery on every backend ------------------------------------------------


class _BadFloat:
    def __float__(self):
        raise ArithmeticError("no value")


def perturbations(p: QPProblem, rng: np.random.Generator, count: int) -> list[dict]:
    """Updates of garbage: absurd finite values, 1e140 / 1e300 vectors, NaN, inf, bad types."""
    n, m = p.n, p.m_ineq
    fixed = [
        {"q": np.full(n, 1e140)},
        {"q": np.r_[1e140, np.zeros(n - 1)]},
        {"q": np.full(n, 1e300)},
        {"q": np.full(n, np.nan)},
        {"q": np.r_[np.inf, np.zeros(n - 1)]},
        {"h": np.full(m, 1e140)},
        {"h": np.full(m, -1e140)},
        {"h": np.full(m, np.nan)},
        {"lb": np.full(n, 2.0), "ub": np.full(n, 1.0)},
        {"q": [1.0, _BadFloat()] + [0.0] * (n - 2)},
        {"q": np.ones(n) * 1j},
        {"q": np.ones(n + 1)},
        {"b": np.array([1e9])},
    ]
    out = list(fixed)
    while len(out) < count:
        key = str(rng.choice(["q", "h", "b"]))
        size = {"q": n, "h": m, "b": p.m_eq}[key]
        out.append({key: rng.choice([-1, 1], size) * 10.0 ** rng.uniform(3, 149, size)})
    return out[:count] if count < len(fixed) else out


def fuzz_backend(backend: str, count: int, seed: int) -> dict[str, float]:
    """Each perturbation, then the normal problem: typed errors only, bounded, honest, solved."""
    rng = np.random.default_rng(seed)
    p = base_problem(seed)
    x_ref = reference(p)
    b = budgeted(backend, p)
    worst = 0.0
    for change in perturbations(p, rng, count):
        try:
            b.update(**change)
        except MpcCasadiError:
            pass  # refused before any solver sees it: the problem is unchanged
        else:
            sol, wall = solve_timed(b)
            worst = max(worst, wall)
            assert wall <= BUDGET + SLACK, (change.keys(), wall, sol.native_status)
            assert_honest(b.problem, sol)
            if not sol.is_solved:
                b.reset_warm_start()  # what the controllers do after a rejected answer
        b.update(q=p.q, h=p.h, b=p.b, lb=p.lb, ub=p.ub)
        sol = solve_restored(b, p)
        worst = max(worst, sol.solve_time)
        assert sol.status in (S.SOLVED, S.SOLVED_INACCURATE), (backend, change.keys(), sol)
        assert_honest(p, sol)
        np.testing.assert_allclose(sol.x, x_ref, atol=1e-3 if sol.status is S.SOLVED else 5e-2)
    return {"worst_solve_s": worst}


@pytest.mark.parametrize("backend", BACKENDS)
def test_garbage_fuzz_and_recovery_short(backend):
    fuzz_backend(backend, count=13, seed=0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("backend", BACKENDS)
def test_garbage_fuzz_and_recovery_long(backend, seed):
    fuzz_backend(backend, count=60, seed=seed)
