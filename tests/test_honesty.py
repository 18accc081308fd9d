"""QP honesty: a "solved" must be right, an "infeasible" must be proven, errors must be typed.

Each failure class found by the independent probe (issue 9) is a case here, run against every
available backend: wrong answers that passed the old absolute check (box multipliers, LP-like
QPs, tiny data, slight non-convexity), infeasibility claims on feasible problems, untyped
exceptions, absurd finite inputs reaching the QP, no recovery after a failure, and seeded random
convex QPs over scales 1e-6…1e3 and condition numbers up to 1e8 compared with a reference.
"""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest
import qpsolvers
from conftest import random_qp, settings_for
from scipy.optimize import linprog

from mpc_casadi.core.errors import MpcCasadiError, ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.delphin2.presets import ONBOARD, ONBOARD_LIMITS, delphin2_controller
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.backend import VerifySettings
from mpc_casadi.qp.certificates import check_primal_certificate
from mpc_casadi.qp.problem import QPProblem, QPSolution
from mpc_casadi.qp.solvers import available_backends, backend_info, make_backend, solve_qp
from mpc_casadi.qp.solvers.hildreth import HildrethBackend
from mpc_casadi.shell.fallback import FallbackSettings

S = SolverStatus
BACKENDS = available_backends()
#: Backends that need a positive definite P (their answer on a singular P is INVALID_INPUT).
NEEDS_PD = {"hildreth", "qpsolvers:quadprog"}


def is_wrong(p: QPProblem, x: np.ndarray, f_ref: float, f_scale: float) -> str:
    """The probe's criterion: objective off by > 1e-4 relative, or a constraint violated > 1e-5."""
    f = p.objective(x)
    viol = p.residuals(x).primal
    if abs(f - f_ref) > 1e-4 * max(abs(f_ref), f_scale):
        return f"objective {f!r} vs reference {f_ref!r}"
    if viol > 1e-5:
        return f"constraint violated by {viol:.3g}"
    return ""


def quadprog_ref(p: QPProblem) -> np.ndarray:
    x = qpsolvers.solve_qp(p.P, p.q, p.G, p.h, p.A, p.b, p.lb, p.ub, solver="quadprog")
    assert x is not None
    return x


# -- 1. a "solved" that is wrong ---------------------------------------------------------------


@pytest.mark.parametrize("backend", BACKENDS)
def test_box_multiplier_case_is_right_or_not_solved(backend):
    # min x² − 4x on [0, 1]: optimum x = 1 (casadi:proxqp said "solved" at 0.9984)
    sol = solve_qp(QPProblem(P=[[2.0]], q=[-4.0], lb=[0.0], ub=[1.0]), backend)
    if sol.is_solved:
        assert abs(sol.x[0] - 1.0) <= 1e-5, (sol.x, sol.native_status)


def test_the_reported_wrong_box_answer_is_rejected_by_the_check():
    p = QPProblem(P=[[2.0]], q=[-4.0], lb=[0.0], ub=[1.0])
    # the stationary multiplier of x = 0.9984 on the upper bound: dual residual 0, gap 3.2e-3
    res = p.residuals(np.array([0.9984]), z_box=np.array([4.0 - 2 * 0.9984]))
    assert res.dual < 1e-12
    assert VerifySettings().failures(res)
    # a multiplier of the wrong sign (a "lower bound" multiplier at the upper bound)
    res = p.residuals(np.array([1.0]), z_box=np.array([-2.0]))
    assert res.dual > 0 or res.sign > 0
    assert any(f.startswith(("sign", "dual", "gap")) for f in VerifySettings().failures(res))


def lp_like(seed: int) -> QPProblem:
    """A bounded LP with a 1e-8 quadratic term (qpsolvers:proxqp said f = −1.5 at optimum −2)."""
    rng = np.random.default_rng(seed)
    n = 4
    G = rng.uniform(0.1, 1.0, (3, n))
    return QPProblem(
        1e-8 * np.eye(n), -rng.uniform(0.5, 1.5, n), G=G, h=np.ones(3), lb=np.zeros(n),
        ub=np.full(n, 2.0),
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_lp_like_qps_solved_means_right(backend):
    for seed in range(3):
        p = lp_like(seed)
        lp = linprog(p.q, A_ub=p.G, b_ub=p.h, bounds=list(zip(p.lb, p.ub, strict=True)))
        sol = solve_qp(p, backend)
        if sol.is_solved:
            assert not is_wrong(p, sol.x, lp.fun, 1.0), (seed, sol.native_status)


def test_lp_like_reported_case_is_not_solved():
    # the answer shape the probe reported: a feasible point at f = −1.5 with optimum −2
    p = QPProblem(np.zeros((2, 2)), [-1.0, -1.0], G=[[1.0, 1.0]], h=[2.0], lb=[0.0, 0.0])
    res = p.residuals(np.array([0.75, 0.75]), z=np.array([1.0]), z_box=np.zeros(2))
    assert res.primal == 0 and res.dual == 0  # passes the old absolute test
    assert VerifySettings().failures(res)  # gap 0.5: not solved


@pytest.mark.parametrize("backend", BACKENDS)
def test_tiny_data_solved_means_right(backend):
    # P, q near 1e-6: the minimiser is that of the unit-scaled problem
    base = random_qp(3, eq=False)
    ref = quadprog_ref(base)
    p = base.with_data(P=1e-6 * base.P, q=1e-6 * base.q)
    sol = make_backend(backend, p).solve()
    if sol.is_solved:
        assert np.max(np.abs(sol.x - ref)) <= 1e-4, (sol.x - ref, sol.native_status)


def test_tiny_data_wrong_answer_fails_the_check():
    base = random_qp(3, eq=False, ineq=False)
    p = base.with_data(P=1e-6 * base.P, q=1e-6 * base.q)
    x_wrong = quadprog_ref(base) * 0.01  # off by up to 0.99·|x|
    x_wrong = np.clip(x_wrong, p.lb, p.ub)
    assert VerifySettings().failures(p.residuals(x_wrong, z_box=np.zeros(p.n)))


@pytest.mark.parametrize("backend", BACKENDS)
def test_slight_nonconvexity_is_nonconvex(backend):
    p = QPProblem(np.diag([1e6, -1e-4]), np.zeros(2), lb=-np.ones(2), ub=np.ones(2))
    assert not p.is_convex()
    assert make_backend(backend, p).solve().status is S.NONCONVEX


def test_convexity_tolerance_is_at_roundoff_level():
    M = np.random.default_rng(0).standard_normal((40, 20))
    P = M @ M.T  # rank 20, PSD up to rounding
    assert QPProblem(P, np.zeros(40)).is_convex()
    # a negative eigenvalue of −1e-10·max|P| is real (the old rule tolerated −1e-9·max|P|)
    assert not QPProblem(P - 1e-10 * np.abs(P).max() * np.eye(40), np.zeros(40)).is_convex()


# -- 2. infeasibility claims must be proven -----------------------------------------------------


class FalseClaimBackend(HildrethBackend):
    """Hildreth that claims PRIMAL_INFEASIBLE (with its multipliers) on every solve."""

    name = "false-claim"

    def _solve(self) -> QPSolution:
        sol = super()._solve()
        sol.status = SolverStatus.PRIMAL_INFEASIBLE
        return sol


def test_unproven_infeasibility_claim_becomes_unknown():
    sol = FalseClaimBackend(random_qp(0)).solve()
    assert sol.status is S.UNKNOWN
    assert sol.info["unverified_claim"] == "primal_infeasible"


@pytest.mark.parametrize("backend", BACKENDS)
def test_infeasible_claims_carry_a_checked_certificate(backend):
    p = QPProblem(np.eye(2), np.zeros(2), G=[[-1.0, -1.0]], h=[-5.0], lb=-np.ones(2), ub=np.ones(2))
    sol = make_backend(backend, p).solve()
    assert sol.status in (S.PRIMAL_INFEASIBLE, S.UNKNOWN, S.NUMERICAL_ERROR)
    if sol.status is S.PRIMAL_INFEASIBLE:
        assert "certificate_source" in sol.info
        assert check_primal_certificate(p, *sol.info["certificate"]).valid


def test_wrong_certificate_is_rejected():
    p = random_qp(1, eq=False)  # feasible
    z = np.ones(p.m_ineq)
    assert not check_primal_certificate(p, z, None, np.ones(p.n)).valid


@pytest.mark.parametrize("backend", BACKENDS)
def test_feasible_problems_are_never_called_infeasible(backend):
    for seed in range(4):
        for kind in (dict(), dict(eq=False), dict(box=False, eq=False)):
            sol = make_backend(backend, random_qp(seed, **kind)).solve()
            assert sol.status is not S.PRIMAL_INFEASIBLE, (seed, kind, sol.native_status)


# -- 3. typed errors, impossible rows ---------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(P=[[1.0], [1.0, 2.0]], q=[0.0, 0.0]),
        dict(P=np.eye(1), q=[0.0], lb=[np.inf]),
        dict(P=np.eye(1), q=[0.0], ub=[-np.inf]),
        dict(P=np.eye(1), q=[0.0], G=[[1.0]], h=[-np.inf]),
        dict(P=np.eye(2), q=[0.0, 0.0], lb=[0.0, 2.0], ub=[1.0, 1.0]),
    ],
)
def test_bad_problems_raise_validation_errors(kwargs):
    with pytest.raises(ValidationError):
        QPProblem(**kwargs)


@pytest.mark.parametrize("backend", BACKENDS)
def test_impossible_update_is_refused_before_the_backend(backend):
    p = random_qp(0, eq=False)
    b = make_backend(backend, p, settings_for(backend))
    for kw in (dict(h=np.full(p.m_ineq, -np.inf)), dict(lb=np.full(p.n, np.inf)),
               dict(ub=np.full(p.n, -np.inf)), dict(lb=p.ub + 1.0)):
        with pytest.raises(ValidationError):
            b.update(**kw)
    assert b.solve().status is S.SOLVED  # the refused update left the problem intact


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_problem_is_solved_by_the_toolkit(backend):
    for p, expected in (
        (QPProblem(np.zeros((0, 0)), np.zeros(0)), S.SOLVED),
        (QPProblem(np.zeros((0, 0)), np.zeros(0), G=np.zeros((1, 0)), h=[1.0]), S.SOLVED),
        (QPProblem(np.zeros((0, 0)), np.zeros(0), G=np.zeros((1, 0)), h=[-1.0]),
         S.PRIMAL_INFEASIBLE),
    ):
        sol = make_backend(backend, p).solve()
        assert sol.status is expected and sol.x.shape == (0,)


def test_controller_ragged_input_is_typed():
    ctrl = delphin2_controller(ONBOARD)
    with pytest.raises(MpcCasadiError):
        ctrl.make_step([[1.0], [2.0, 3.0]], [1.0, 0.0])
    with pytest.raises(MpcCasadiError):
        ctrl.make_step([0.0, 0.0], [[1.0], [2.0, 3.0]])


# -- 4. absurd finite inputs never reach the QP -------------------------------------------------


def spy_updates(ctrl: MPCController) -> list[dict]:
    seen: list[dict] = []
    update = ctrl.backend.update

    def spy(**kw):
        seen.append({k: np.array(v) for k, v in kw.items()})
        return update(**kw)

    ctrl.backend.update = spy
    return seen


@pytest.mark.parametrize("value", [1e300, -1e300, 1e9])
def test_absurd_setpoint_never_reaches_the_qp(value):
    ctrl = delphin2_controller(ONBOARD)
    seen = spy_updates(ctrl)
    for _ in range(5):
        ctrl.make_step([0.0, 0.0], [1.0, 0.0])
    for _ in range(5):
        ctrl.make_step([0.0, 0.0], [value, 0.0])
    assert ctrl.counters.invalid_setpoint == 5
    assert max(float(np.abs(s["q"]).max()) for s in seen) < 1e8


def test_repeated_absurd_depth_words_are_not_reacquired():
    ctrl = delphin2_controller(ONBOARD)
    seen = spy_updates(ctrl)
    for _ in range(5):
        ctrl.make_step([0.0, 0.0], [1.0, 0.0])
    for _ in range(ONBOARD_FALLBACK_REACQUIRE + 5):
        ctrl.make_step([1e300, 0.0], [1.0, 0.0])
    assert ctrl.counters.reacquired == 0
    assert ctrl.counters.invalid_measurement == ONBOARD_FALLBACK_REACQUIRE + 5
    assert max(float(np.abs(s["q"]).max()) for s in seen) < 1e8


ONBOARD_FALLBACK_REACQUIRE = FallbackSettings().reacquire_after


def test_delphin2_ranges_accept_the_documented_operations():
    ctrl = delphin2_controller(ONBOARD)
    for depth in (0.0, 1.0, 2.5, 3.0):  # surface, tank step, demand limit, lake mission
        ctrl.make_step([0.0, 0.0], [depth, 0.0])
    assert ctrl.counters.invalid_setpoint == 0


def test_infinite_residual_is_never_accepted_even_onboard():
    ctrl = delphin2_controller(ONBOARD)
    sol = QPSolution(x=np.zeros(ctrl.backend.problem.n), status=S.SOLVED_INACCURATE, backend="x")
    assert sol.residuals.primal == np.inf
    assert not ctrl._accepted(sol)


# -- 5. cold retry, recovery, bounds ------------------------------------------------------------


class FlakyBackend(HildrethBackend):
    """Hildreth that claims infeasibility on every solve after the first since a reset (a stale
    workspace, as ProxQP's warm start in the soft-constrained loop)."""

    name = "flaky"

    def __init__(self, *args, **kwargs):
        self.since_reset = 0
        super().__init__(*args, **kwargs)

    def reset_warm_start(self) -> None:
        self.since_reset = 0
        super().reset_warm_start()

    def _solve(self) -> QPSolution:
        stale = self.since_reset > 0
        self.since_reset += 1
        sol = super()._solve()
        if stale:
            sol.status = SolverStatus.PRIMAL_INFEASIBLE
        return sol


def test_unverified_claim_is_retried_cold_and_counted():
    plant = delphin2_linear(variant="paper", thruster_lag=False).discretize(0.1)
    ctrl = MPCController(plant, MPCSettings(Np=30, Nc=4, du_weight=12.0), ONBOARD_LIMITS,
                         u0=[0.7, 0.7])
    ctrl.backend = FlakyBackend(ctrl.formulation.template())
    for k in range(20):
        ctrl.make_step([0.02 * k, 0.0], [3.0, 0.0])
    assert ctrl.counters.cold_retries > 0
    assert any(r.cold_retry for r in ctrl.log)
    assert ctrl.counters.qp == 20  # every retried step ended with a QP answer
    off = MPCController(plant, MPCSettings(Np=30, Nc=4, du_weight=12.0), ONBOARD_LIMITS,
                        u0=[0.7, 0.7], fallback=replace(FallbackSettings(), cold_retry=False))
    off.backend = FlakyBackend(off.formulation.template())
    for k in range(20):
        off.make_step([0.02 * k, 0.0], [3.0, 0.0])
    assert off.counters.cold_retries == 0 and off.counters.qp < 20


def test_absurd_magnitudes_are_refused_before_the_backend():
    p = random_qp(4, eq=False)
    with pytest.raises(ValidationError):
        p.with_data(q=1e300 * np.ones(p.n))
    b = make_backend("hildreth", p)
    with pytest.raises(ValidationError):
        b.update(q=np.full(p.n, 1e300))
    with pytest.raises(ValidationError):
        b.update(h=np.r_[1e300, np.inf, p.h[2:]])
    b.update(h=np.r_[1e100, np.inf, p.h[2:]])  # large but representable: accepted


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_recovers_after_a_failure(backend):
    p = random_qp(4, eq=False)
    b = make_backend(backend, p, settings_for(backend))
    assert b.solve().status is S.SOLVED
    # the failure: badly scaled data (qpOASES then failed every later QP, "Unable to perform
    # homotopy", until rebuilt), then an infeasible QP
    b.update(q=1e12 * np.sign(p.q))
    b.solve()
    b.update(q=p.q, h=np.full(p.m_ineq, -1e3))
    assert not b.solve().is_solved
    b.reset_warm_start()  # what the controller does after a rejected answer
    b.update(q=p.q * 1.01, h=p.h)
    sol = b.solve()
    fresh = make_backend(backend, p.with_data(q=p.q * 1.01), settings_for(backend)).solve()
    assert sol.status is S.SOLVED, (sol.native_status, sol.info.get("downgraded"))
    assert np.max(np.abs(sol.x - fresh.x)) <= 1e-4


@pytest.mark.parametrize("backend", [b for b in BACKENDS if backend_info(b)[b]["bound"] == "time"])
def test_time_limit_is_honoured(backend):
    p = random_qp(5)
    b = make_backend(backend, p)
    b.set_time_limit(1e-9)
    sol = b.solve()  # a status, never an exception
    assert not sol.is_solved or sol.residuals.primal < 1e-6
    assert sol.solve_time < 1.0


def test_backend_info_says_how_every_backend_is_bounded():
    # issue 18: no backend is left unbounded any more (quadprog and the iteration-capped ones
    # get the process guard); the library's own limit where it has one
    info = backend_info()
    assert set(info) == set(BACKENDS)
    assert {v["bound"] for v in info.values()} <= {"time", "process"}
    assert all(v["bound_detail"] for v in info.values())
    if "qpsolvers:quadprog" in info:
        assert info["qpsolvers:quadprog"]["bound"] == "process"
    assert info["hildreth"]["bound"] == "time"
    if "osqp" in info:
        assert info["osqp"]["bound"] == "time"


# -- 6. seeded random convex QPs over scales and conditioning ------------------------------------


def random_scaled_qp(seed: int) -> tuple[QPProblem, float, float]:
    """Strictly convex QP with scale s ∈ [1e-6, 1e3] on (P, q) and cond(P) ∈ [1, 1e8].

    Returns the problem, the scale and the reference optimum of the unit-scale problem (its
    minimiser is the same; the objective is s times it).
    """
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(3, 9))
    s = 10.0 ** rng.uniform(-6, 3)
    cond = 10.0 ** rng.uniform(0, 8)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    P = Q @ np.diag(np.logspace(0, -np.log10(cond), n)) @ Q.T
    q = rng.standard_normal(n)
    x0 = rng.uniform(-0.5, 0.5, n)
    G = rng.standard_normal((n, n))
    h = G @ x0 + rng.uniform(0.0, 0.3, n)
    unit = QPProblem(P, q, G=G, h=h, lb=-np.ones(n), ub=np.ones(n))
    x_ref = quadprog_ref(unit)
    return unit.with_data(P=s * P, q=s * q), s, unit.objective(x_ref)


def check_random_set(seeds) -> list[str]:
    wrong = []
    for seed in seeds:
        p, s, f_unit = random_scaled_qp(seed)
        for backend in BACKENDS:
            sol = make_backend(backend, p).solve()
            assert sol.status is not S.PRIMAL_INFEASIBLE, (seed, backend)
            if sol.is_solved:
                unit = p.with_data(P=p.P / s, q=p.q / s)
                why = is_wrong(unit, sol.x, f_unit, 1.0)
                if why:
                    wrong.append(f"seed {seed} {backend}: {why}")
    return wrong


def test_random_scaled_qps_solved_means_right():
    assert check_random_set(range(8)) == []


@pytest.mark.slow
def test_random_scaled_qps_solved_means_right_large():
    assert check_random_set(range(8, 208)) == []


# -- 7. the soft-constrained closed loop (ProxQP's false infeasibility) -------------------------


def test_false_infeasible_in_the_soft_loop_is_caught_and_retried():
    from mpc_casadi.core.constraints import SoftOutputConstraints
    from mpc_casadi.delphin2.presets import ONBOARD_LIMITS as LIMITS
    from mpc_casadi.delphin2.presets import tank_simulator
    from mpc_casadi.sim.closed_loop import run_closed_loop

    plant = delphin2_linear(variant="paper", thruster_lag=True).discretize(0.1)
    ctrl = MPCController(
        plant, MPCSettings(Np=50, Nc=8, du_weight=1.25), LIMITS, u0=[0.7, 0.7],
        output_constraints=SoftOutputConstraints([-np.inf, -np.inf], [1.05, np.inf]),
        backend="proxqp",
    )
    sim = tank_simulator(seed=2, depth_noise=0.0, pitch_noise_deg=0.0)
    run = run_closed_loop(ctrl, sim, [1.0, 0.0], 200)
    assert run.limit_violations() == 0
    assert ctrl.counters.statuses.get("primal_infeasible", 0) == 0  # feasible by construction


# -- 8. the C code refuses -ffast-math ----------------------------------------------------------


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
@pytest.mark.parametrize("flag", ["-ffast-math", "-ffinite-math-only"])
def test_generated_c_refuses_fast_math(tmp_path, flag):
    from mpc_casadi.codegen import generate
    from mpc_casadi.codegen.build import compile_objects
    from mpc_casadi.core.errors import CodegenError

    res = generate(delphin2_controller(ONBOARD), tmp_path / "b", prefix="fm")
    with pytest.raises(CodegenError, match="must not be compiled with -ffast-math"):
        compile_objects(res, tmp_path / "obj", extra_flags=[flag])
    assert compile_objects(res, tmp_path / "obj_ok", extra_flags=["-O3"])  # without: fine
