"""Issue 18: the per-solve wall-clock budget (default, strict bound, linear and NMPC)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.status import SolverStatus as S
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.shell.fallback import DEFAULT_SOLVE_TIME_PERIODS, FallbackSettings

proxsuite = pytest.importorskip("proxsuite")

#: The budget of the stalling-backend tests: 3 periods of 0.1 s.
PERIODS = 3.0
BUDGET = 0.3
#: What a solve call may end past its budget in these tests: the scheduler delay of the test
#: process itself on a loaded machine (the guard kills at least 20 ms before the limit).
TOLERANCE = 0.02
LIMITS = InputConstraints([0.7, 0.7], [10.0, 10.0], [-2.0, -2.0], [2.0, 2.0])
X_REST = np.array([0.0, 0.0, 0.0, 0.0, 0.7, 0.7])


def wide_open(periods: float = PERIODS) -> FallbackSettings:
    """Fallback settings that let an absurd set-point reach the QP (q ≈ 1e130: ProxQP stalls)."""
    return FallbackSettings(
        setpoint_valid_min=-np.inf, setpoint_valid_max=np.inf, output_min=-np.inf,
        output_max=np.inf, max_innovation=np.inf, solve_time_periods=periods,
    )


def linear_plant():
    from mpc_casadi.delphin2 import delphin2_linear

    return delphin2_linear(variant="paper", thruster_lag=True).discretize(0.1)


def test_default_budget_is_five_periods_of_the_controller():
    from mpc_casadi.linear.controller import MPCController
    from mpc_casadi.linear.settings import MPCSettings

    assert DEFAULT_SOLVE_TIME_PERIODS == 5.0
    assert FallbackSettings().solve_time_periods == DEFAULT_SOLVE_TIME_PERIODS
    ctrl = MPCController(linear_plant(), MPCSettings(Np=10, Nc=3), LIMITS, backend="daqp")
    assert ctrl.backend.time_limit == pytest.approx(0.5)  # 5 × 0.1 s
    assert ctrl.backend.native_time_limit < ctrl.backend.time_limit  # room for the check


def test_linear_controller_with_a_stalling_backend_times_out_within_the_budget():
    """ProxQP on q ≈ 1e130 (it ran 101–167 s on such data) ends at the budget, then recovers."""
    from mpc_casadi.linear.controller import MPCController
    from mpc_casadi.linear.settings import MPCSettings

    # one period (0.1 s): since its warm-start fix ProxQP ends this QP on its own with an
    # unverified infeasibility claim after about 0.28 s on a quiet machine (measured), which
    # raced the 0.3 s budget of the other tests
    ctrl = MPCController(
        linear_plant(), MPCSettings(Np=10, Nc=3, du_weight=2.0), LIMITS, backend="proxqp",
        u0=[0.7, 0.7], fallback=wide_open(1.0),
    )
    budget = 0.1
    assert ctrl.backend.time_limit == pytest.approx(budget)
    y = np.zeros(2)
    ctrl.make_step(y, [1.0, 0.0])
    assert ctrl.log[-1].source == "qp"
    t0 = time.perf_counter()
    u = ctrl.make_step(y, [1e130, 0.0])
    step = time.perf_counter() - t0
    rec = ctrl.log[-1]
    assert rec.status is S.TIME_LIMIT and rec.source != "qp"
    assert rec.solve_time <= budget + TOLERANCE, rec.solve_time
    assert step <= budget + 0.1, step  # the rest of the step (observer, records) is small
    assert np.all((u >= LIMITS.u_min) & (u <= LIMITS.u_max))
    for _ in range(3):  # the killed worker's successor is ready: normal data is solved again
        ctrl.make_step(y, [1.0, 0.0])
    assert ctrl.log[-1].source == "qp"


@pytest.mark.parametrize("solver", ["rti", "sqp"])
def test_nmpc_with_a_stalling_backend_times_out_within_the_step_budget(solver):
    """Every NMPC backend is bounded (ProxQP has no limit of its own): one guard worker serves
    every step's new QP; the SQP iterations share the step budget."""
    from mpc_casadi.delphin2 import ONBOARD_LIMITS, delphin2_model
    from mpc_casadi.nmpc import NMPCController, NMPCSettings

    ctrl = NMPCController(
        delphin2_model(), NMPCSettings(Np=10, dt=0.1, Nc=3, solver=solver, max_iter=5),
        ONBOARD_LIMITS, backend="proxqp", x0=X_REST, estimator="state", fallback=wide_open(),
    )
    ctrl.make_step(X_REST, [1.0, 0.0])
    guard = ctrl._bounded._guard
    pid = guard._slot.worker.pid
    for _ in range(3):
        ctrl.make_step(X_REST, [1.0, 0.0])
        assert ctrl.log[-1].source == "qp"
    assert ctrl._bounded._guard is guard and guard._slot.worker.pid == pid  # no new process
    assert guard.restarts == 0
    statuses = set()
    for _ in range(3):  # ProxQP stalls on these QPs (SQP: some end at once as unverified claims)
        t0 = time.perf_counter()
        ctrl.make_step(X_REST, [1e130, 0.0])
        step = time.perf_counter() - t0
        rec = ctrl.log[-1]
        statuses.add(rec.status)
        assert rec.source != "qp" and rec.status in (S.TIME_LIMIT, S.UNKNOWN), rec.status
        assert rec.solve_time <= BUDGET + TOLERANCE, rec.solve_time
        assert step <= BUDGET + 0.15, step
    assert S.TIME_LIMIT in statuses
    for _ in range(3):
        ctrl.make_step(X_REST, [1.0, 0.0])
    assert ctrl.log[-1].source == "qp"
    assert ctrl._bounded._guard is guard and 1 <= guard.restarts <= 3


def test_nmpc_ipopt_is_bounded_by_the_step_budget():
    from mpc_casadi.delphin2 import ONBOARD_LIMITS, delphin2_model
    from mpc_casadi.nmpc import NMPCController, NMPCSettings

    # 1e-4 periods = 10 µs: IPOPT stops at its first wall-clock check
    ctrl = NMPCController(
        delphin2_model(), NMPCSettings(Np=10, dt=0.1, Nc=3, solver="ipopt"), ONBOARD_LIMITS,
        x0=X_REST, estimator="state", fallback=FallbackSettings(solve_time_periods=1e-4),
    )
    ctrl.make_step(X_REST, [1.0, 0.0])
    assert ctrl.log[-1].status is S.TIME_LIMIT and ctrl.log[-1].source != "qp"
    free = NMPCController(
        delphin2_model(), NMPCSettings(Np=10, dt=0.1, Nc=3, solver="ipopt"), ONBOARD_LIMITS,
        x0=X_REST, estimator="state", fallback=FallbackSettings(solve_time_periods=0),
    )
    free.make_step(X_REST, [1.0, 0.0])
    assert free.log[-1].status is S.SOLVED


def test_proxqp_warm_start_survives_the_update():
    """proxsuite's update() under NO_INITIAL_GUESS cleared the previous result: the warm start
    then took 1524 inner iterations (1.7–6.4 s) on the sparse Delphin2 QP instead of 5."""
    from mpc_casadi.delphin2.presets import tank_simulator
    from mpc_casadi.linear.controller import MPCController
    from mpc_casadi.linear.settings import MPCSettings
    from mpc_casadi.qp.solvers.proxqp_ import ProxQPSettings
    from mpc_casadi.sim.closed_loop import run_closed_loop

    s = MPCSettings(Np=40, Nc=5, du_weight=2.0, constrained_moves=None, formulation="sparse")
    ctrl = MPCController(
        linear_plant(), s, LIMITS, backend="proxqp", u0=[0.7, 0.7],
        backend_settings=ProxQPSettings(eps_abs=1e-10, eps_duality_gap_abs=1e-10),
        fallback=FallbackSettings(solve_time_periods=0),
    )
    res = run_closed_loop(ctrl, tank_simulator(seed=3), [1.0, 0.0], 4)
    assert set(res.statuses) == {"solved"}
    assert ctrl.backend._qp.results.info.iter <= 10  # inner iterations of the last warm solve
    assert max(res.iterations[1:]) <= 8, res.iterations  # 17 outer iterations before


def test_guard_ships_a_plain_problem_and_kills_before_the_limit():
    from mpc_casadi.qp import guard

    class Prepared(QPProblem):
        pass

    p = Prepared(np.eye(2), np.ones(2))
    plain = guard.shipped(p)
    assert type(plain) is QPProblem
    np.testing.assert_array_equal(plain.P, p.P)
    assert guard.shipped(plain) is plain
    assert guard.kill_margin(0.5) >= guard.KILL_MARGIN
    assert guard.kill_margin(0.04) <= 0.01  # at most a quarter of the limit


@pytest.mark.parametrize("solver", ["sqp", "ipopt"])
def test_general_ocp_is_bounded_by_the_step_budget(solver):
    """The general OCP path (here: scaling) builds its own QPs and IPOPT: both get the budget."""
    from mpc_casadi.delphin2 import ONBOARD_LIMITS, delphin2_model
    from mpc_casadi.nmpc import NMPCController, NMPCSettings

    kw = {"backend": "proxqp", "fallback": wide_open(1.0)} if solver == "sqp" else {
        "fallback": FallbackSettings(solve_time_periods=1e-4)}
    ctrl = NMPCController(
        delphin2_model(), NMPCSettings(Np=10, dt=0.1, Nc=3, solver=solver, max_iter=5),
        ONBOARD_LIMITS, x0=X_REST, estimator="state", scaling="auto", **kw,
    )
    assert ctrl.general is not None
    if solver == "ipopt":  # 10 µs: IPOPT stops at its first wall-clock check
        ctrl.make_step(X_REST, [1.0, 0.0])
        assert ctrl.log[-1].status is S.TIME_LIMIT and ctrl.log[-1].source != "qp"
        return
    ctrl.make_step(X_REST, [1.0, 0.0])
    assert ctrl.log[-1].source == "qp"
    statuses = set()
    for _ in range(2):  # ProxQP stalls on these QPs
        t0 = time.perf_counter()
        ctrl.make_step(X_REST, [1e130, 0.0])
        step = time.perf_counter() - t0
        rec = ctrl.log[-1]
        statuses.add(rec.status)
        assert rec.source != "qp" and rec.status in (S.TIME_LIMIT, S.UNKNOWN), rec.status
        assert step <= 0.1 + 0.15, step  # one period (see the linear test)
    assert S.TIME_LIMIT in statuses
    ctrl.make_step(X_REST, [1.0, 0.0])
    ctrl.make_step(X_REST, [1.0, 0.0])
    assert ctrl.log[-1].source == "qp"
