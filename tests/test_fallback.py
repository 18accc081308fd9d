"""The fallback ladder under forced solver failures: shifted plan, then hold, always inside limits.

A tiny :class:`HildrethBackend` subclass plays a scripted failure per solve (NUMERICAL_ERROR,
NaN x, MAX_ITER with violated constraints, a native "solved" with a large residual that the
toolkit must downgrade, exceptions, ...). The controller must then use the previous plan shifted
by one move, then hold; expose counters and statuses; drop the warm start; keep the applied
input inside the amplitude and rate limits; keep its internal input equal to the applied one
(no windup); and feed the observer the move that was actually applied.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mpc_casadi.core.status import SolverStatus
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.backend import QPBackend
from mpc_casadi.qp.problem import QPProblem, QPSolution
from mpc_casadi.qp.solvers.hildreth import HildrethBackend, HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings

PLANT = delphin2_linear(variant="paper", thruster_lag=False).discretize(0.1)
NC = 4
SETTINGS = MPCSettings(Np=30, Nc=NC, du_weight=12.0, constrained_moves=1)
LIM = ONBOARD_LIMITS
NU = 2

#: failure modes whose answer the controller must reject, and the status it must record
REJECTED = {
    "numerical_error": SolverStatus.NUMERICAL_ERROR,
    "nan_x_solved": SolverStatus.SOLVED_INACCURATE,  # native "solved", toolkit downgrades
    "max_iter_violated": SolverStatus.MAX_ITER,
    "solved_violated": SolverStatus.SOLVED_INACCURATE,  # native "solved", toolkit downgrades
    "raise_value": SolverStatus.NUMERICAL_ERROR,  # ValueError inside the backend
    "raise_arith": SolverStatus.NUMERICAL_ERROR,  # ZeroDivisionError inside the backend
    # a native "infeasible" on this feasible QP has no certificate: the toolkit says unknown
    "primal_infeasible": SolverStatus.UNKNOWN,
    "unknown": SolverStatus.UNKNOWN,
}


class ForcedBackend(HildrethBackend):
    """Hildreth that plays ``script`` (one mode per solve), then ``default``."""

    def __init__(self, *args, **kwargs):
        self.script: list[str] = []
        self.default = "ok"
        self.warm_at_solve: list[bool] = []
        self.resets = 0
        self.last_ok_x: np.ndarray | None = None
        super().__init__(*args, **kwargs)

    def reset_warm_start(self):
        self.resets += 1
        super().reset_warm_start()

    def _solve(self):
        self.warm_at_solve.append(self._warm is not None)
        mode = self.script.pop(0) if self.script else self.default
        n = self.problem.n
        if mode in ("raise_value", "raise_arith", "raise_type", "raise_key"):
            exc = {
                "raise_value": ValueError,
                "raise_arith": ZeroDivisionError,
                "raise_type": TypeError,
                "raise_key": KeyError,
            }[mode]
            raise exc("forced failure")
        if mode == "wrong_length":
            return QPSolution(x=np.zeros(n + 1), status=SolverStatus.SOLVED, backend=self.name)
        true = super()._solve()
        if mode == "ok":
            self.last_ok_x = np.array(true.x)
            return true
        if mode == "max_iter_good":
            true.status = SolverStatus.MAX_ITER
            return true
        x_bad = np.array(true.x) + 50.0  # violates u_max and the rate limit by ~50 N
        table = {
            "numerical_error": (np.full(n, np.nan), SolverStatus.NUMERICAL_ERROR),
            "nan_x_solved": (np.full(n, np.nan), SolverStatus.SOLVED),
            "max_iter_violated": (x_bad, SolverStatus.MAX_ITER),
            "solved_violated": (x_bad, SolverStatus.SOLVED),
            "huge_inaccurate": (np.full(n, 1e6), SolverStatus.SOLVED_INACCURATE),
            "primal_infeasible": (x_bad, SolverStatus.PRIMAL_INFEASIBLE),
            "unknown": (np.full(n, np.nan), SolverStatus.UNKNOWN),
        }
        x, status = table[mode]
        return QPSolution(x=x, status=status, backend=self.name, native_status=f"forced {mode}")


def make_ctrl(fallback: FallbackSettings | None = None, warm: bool = True) -> MPCController:
    # the ladder itself, without the one cold retry (its neutral setting; tests/test_honesty.py
    # covers the retry): each scripted failure then reaches the ladder
    fallback = replace(fallback or FallbackSettings(), cold_retry=False)
    ctrl = MPCController(PLANT, SETTINGS, LIM, u0=[0.7, 0.7], fallback=fallback)
    ctrl.backend = ForcedBackend(ctrl.formulation.template(), HildrethSettings(warm_start=warm))
    return ctrl


def y_seq(k: int) -> np.ndarray:
    return np.array([0.02 * k, 0.01 * np.sin(k / 3)])


R_DEEP = np.array([3.0, 0.0])  # a big step: the rate and amplitude limits are active


def run(
    ctrl: MPCController, modes: list[str], start: int = 0, r: np.ndarray = R_DEEP
) -> list[np.ndarray]:
    ctrl.backend.script = list(modes)
    return [ctrl.make_step(y_seq(start + k), r) for k in range(len(modes))]


def assert_inside_limits(ctrl: MPCController, us: list[np.ndarray], u_start: np.ndarray) -> None:
    prev = np.asarray(u_start, dtype=float)
    for u in us:
        assert np.all(np.isfinite(u))
        assert np.all(u >= LIM.u_min - 1e-12) and np.all(u <= LIM.u_max + 1e-12), u
        du = u - prev
        assert np.all(du >= LIM.du_min - 1e-12) and np.all(du <= LIM.du_max + 1e-12), du
        prev = u


# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", sorted(REJECTED))
def test_rejected_answer_falls_back_to_the_shifted_plan(mode):
    ctrl = make_ctrl()
    run(ctrl, ["ok"] * 5)
    plan = ctrl.formulation.delta_u(ctrl.backend.last_ok_x)
    u_prev = ctrl.u
    (u,) = run(ctrl, [mode], start=5)
    rec = ctrl.log[-1]
    assert rec.source == "shifted_plan"
    assert rec.status is REJECTED[mode]
    np.testing.assert_allclose(rec.du_solver, plan[NU : 2 * NU])
    np.testing.assert_allclose(u, LIM.clamp(u_prev, plan[NU : 2 * NU]))
    assert ctrl.counters.shifted_plan == 1 and ctrl.counters.qp == 5
    assert ctrl.counters.statuses[REJECTED[mode].value] == 1


def test_shifted_plan_applies_the_remaining_moves_in_order():
    ctrl = make_ctrl()
    run(ctrl, ["ok"] * 5)
    plan = ctrl.formulation.delta_u(ctrl.backend.last_ok_x).reshape(NC, NU)
    for i in range(1, NC):
        u_prev = ctrl.u
        (u,) = run(ctrl, ["numerical_error"], start=5 + i)
        assert ctrl.log[-1].source == "shifted_plan"
        np.testing.assert_allclose(ctrl.log[-1].du_solver, plan[i])
        np.testing.assert_allclose(u, LIM.clamp(u_prev, plan[i]))


def test_when_the_plan_is_exhausted_the_input_is_held():
    ctrl = make_ctrl()
    run(ctrl, ["ok"] * 5)
    us = run(ctrl, ["numerical_error"] * (NC + 5), start=5)
    tail = us[NC - 1 :]
    for u in tail:
        np.testing.assert_array_equal(u, tail[0])  # no further moves once the plan is used up


def test_sources_switch_to_hold_after_nc_minus_one_shifts():
    ctrl = make_ctrl()
    run(ctrl, ["ok"] * 5)
    run(ctrl, ["numerical_error"] * (NC + 3), start=5)
    sources = [rec.source for rec in ctrl.log[5:]]
    assert sources == ["shifted_plan"] * (NC - 1) + ["hold"] * 4
    assert ctrl.counters.hold == 4


def test_failure_at_the_first_step_holds_the_initial_input():
    ctrl = make_ctrl()
    (u,) = run(ctrl, ["numerical_error"])
    np.testing.assert_array_equal(u, [0.7, 0.7])
    assert ctrl.log[-1].source == "hold" and ctrl.counters.hold == 1


def test_recovers_to_the_qp_after_failures():
    ctrl = make_ctrl()
    run(ctrl, ["ok"] * 3 + ["max_iter_violated"] * 3 + ["ok"] * 2)
    assert [rec.source for rec in ctrl.log] == ["qp"] * 3 + ["shifted_plan"] * 3 + ["qp"] * 2


def test_counters_and_statuses_match_the_step_log():
    rng = np.random.default_rng(3)
    modes = list(rng.choice(["ok", *sorted(REJECTED)], size=200, p=[0.6] + [0.05] * len(REJECTED)))
    ctrl = make_ctrl()
    run(ctrl, modes)
    c = ctrl.counters
    sources = [rec.source for rec in ctrl.log]
    assert (c.qp, c.shifted_plan, c.hold) == tuple(
        sources.count(s) for s in ("qp", "shifted_plan", "hold")
    )
    assert c.qp == modes.count("ok")
    statuses: dict[str, int] = {}
    for rec in ctrl.log:
        statuses[rec.status.value] = statuses.get(rec.status.value, 0) + 1
    assert c.statuses == statuses
    assert sum(c.statuses.values()) == len(modes)


@pytest.mark.parametrize("mode", ["max_iter_violated", "solved_violated", "numerical_error"])
def test_warm_start_is_dropped_after_a_rejected_answer(mode):
    ctrl = make_ctrl(warm=True)
    r_up = np.array([-3.0, 0.0])  # asks for less than the minimum thrust: u_min is active
    run(ctrl, ["ok"] * 5, r=r_up)
    assert ctrl.backend._warm is not None  # the limits are active: Hildreth kept its λ
    assert ctrl.backend.warm_at_solve[-1] is True
    resets = ctrl.backend.resets
    run(ctrl, [mode, "ok"], start=5, r=r_up)
    assert ctrl.backend.resets > resets
    assert ctrl.backend.warm_at_solve[-1] is False  # the solve after the failure started cold


def test_max_iter_with_small_residual_is_accepted_by_default_not_when_only_solved_is():
    lax, strict = make_ctrl(), make_ctrl(FallbackSettings(accept=("solved",)))
    for ctrl in (lax, strict):
        run(ctrl, ["ok"] * 3 + ["max_iter_good"])
    assert lax.log[-1].source == "qp"
    assert strict.log[-1].source == "shifted_plan"
    assert lax.log[-1].status is strict.log[-1].status is SolverStatus.MAX_ITER


def test_native_solved_with_violated_constraints_is_downgraded_and_recorded():
    ctrl = make_ctrl()
    run(ctrl, ["ok", "solved_violated"])
    rec = ctrl.log[-1]
    assert rec.status is SolverStatus.SOLVED_INACCURATE
    assert rec.primal_residual > 10.0
    assert rec.source == "shifted_plan"
    assert ctrl.counters.statuses.get("solved", 0) == 1  # only the genuine one


def test_onboard_fallback_accepts_garbage_but_the_clamp_keeps_the_limits():
    ctrl = make_ctrl(FallbackSettings.onboard())
    u0 = ctrl.u
    us = run(ctrl, ["ok", "huge_inaccurate", "max_iter_violated", "ok", "huge_inaccurate"])
    assert [rec.source for rec in ctrl.log] == ["qp"] * 5
    assert_inside_limits(ctrl, us, u0)
    # the garbage plan asked for +1e6 N: the applied move is exactly the rate limit
    np.testing.assert_allclose(us[1] - us[0], np.minimum(LIM.du_max, LIM.u_max - us[0]))


ALL_MODES = [*sorted(REJECTED), "ok", "max_iter_good", "huge_inaccurate"]


@pytest.mark.parametrize("fallback", [None, FallbackSettings.onboard()], ids=["default", "onboard"])
def test_applied_input_always_inside_amplitude_and_rate_limits(fallback):
    rng = np.random.default_rng(11)
    ctrl = make_ctrl(fallback)
    u0 = ctrl.u
    modes = list(rng.choice(ALL_MODES, size=300))
    ctrl.backend.script = modes
    us = []
    for _ in range(len(modes)):
        r = np.array([rng.uniform(-5.0, 10.0), rng.uniform(-1.0, 1.0)])
        y = np.array([rng.uniform(-3.0, 10.0), rng.uniform(-1.0, 1.0)])
        us.append(ctrl.make_step(y, r))
        np.testing.assert_array_equal(ctrl.u, us[-1])  # internal input == applied input
        np.testing.assert_array_equal(ctrl.log[-1].u, us[-1])
    assert_inside_limits(ctrl, us, u0)
    # the clamp must actually have been exercised for this test to mean anything
    clamped = [not np.allclose(rec.du_applied, rec.du_solver) for rec in ctrl.log]
    assert sum(clamped) > 10


def test_next_qp_is_built_from_the_applied_input_no_windup():
    ctrl = make_ctrl(FallbackSettings.onboard())
    hs = []
    original_update = ctrl.backend.update

    def spy_update(**vectors):
        hs.append(np.array(vectors["h"]))
        original_update(**vectors)

    ctrl.backend.update = spy_update
    us = run(ctrl, ["huge_inaccurate", "ok", "huge_inaccurate", "ok", "ok"])
    gamma = ctrl.formulation.constraints.gamma
    np.testing.assert_allclose(hs[0], gamma(np.array([0.7, 0.7])))
    for k in range(1, len(us)):
        np.testing.assert_allclose(hs[k], gamma(us[k - 1]))  # the clamped, applied input


def test_observer_is_fed_the_applied_move_not_the_planned_one():
    ctrl = make_ctrl(FallbackSettings.onboard())
    fed = []
    original_predict = ctrl.observer.predict

    def spy_predict(du):
        fed.append(np.array(du))
        original_predict(du)

    ctrl.observer.predict = spy_predict
    u_prev = ctrl.u
    us = run(ctrl, ["ok", "huge_inaccurate", "numerical_error", "ok", "max_iter_violated"])
    for k, u in enumerate(us):
        np.testing.assert_allclose(fed[k], u - u_prev)
        np.testing.assert_allclose(fed[k], ctrl.log[k].du_applied)
        u_prev = u
    assert not np.allclose(ctrl.log[1].du_solver, ctrl.log[1].du_applied)  # clamp was active


@pytest.mark.parametrize("mode", ["raise_type", "raise_key", "wrong_length"])
def test_no_backend_exception_escapes_make_step(mode):
    ctrl = make_ctrl()
    run(ctrl, ["ok"] * 3)
    (u,) = run(ctrl, [mode], start=3)
    assert ctrl.log[-1].source == "shifted_plan"
    assert ctrl.log[-1].status is SolverStatus.NUMERICAL_ERROR
    assert_inside_limits(ctrl, [u], ctrl.log[-2].u)


class _WrongSignDuals(QPBackend):
    """Returns a non-optimal boundary point whose residuals vanish with a negative multiplier."""

    name = "wrong_sign"

    def _setup(self):
        pass

    def _solve(self):
        return QPSolution(
            x=np.array([0.5]), z=np.array([-1.5]), status=SolverStatus.SOLVED, backend=self.name
        )


def test_verification_rejects_negative_inequality_multipliers():
    # min ½x² + x  s.t. x ≤ 0.5: optimum x = −1 (constraint inactive, z = 0).
    # x = 0.5 with z = −1.5 has zero primal, stationarity and gap residuals, but z < 0.
    problem = QPProblem(np.eye(1), np.array([1.0]), np.eye(1), np.array([0.5]))
    sol = _WrongSignDuals(problem).solve()
    assert sol.residuals.primal == 0.0 and sol.residuals.dual == 0.0
    assert sol.status is not SolverStatus.SOLVED
