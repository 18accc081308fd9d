"""The NMPC and its EKF on a model with a restricted domain: the tank ẋ = −√x + u, x ≥ 0."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import mpc_casadi as mc
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.estimation.ekf import DisturbanceEKF, offset_free_kinds
from mpc_casadi.nmpc import NMPCController, NMPCSettings

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")


def _model() -> mc.Model:
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    return mc.Model(x, u, -ca.sqrt(x) + u, x)


def _controller(solver: str = "rti", formulation: str = "auto", x0: float = 1.0,
                **kw) -> NMPCController:
    settings = NMPCSettings(Np=20, dt=0.5, Nc=5, output_weight=1.0, du_weight=0.1, substeps=10,
                            solver=solver, formulation=formulation)
    limits = mc.InputConstraints(u_min=[0.0], u_max=[2.0], du_min=[-1.0], du_max=[1.0])
    return NMPCController(_model(), settings, limits, x0=[x0], u0=[1.0], **kw)


def _plant(x: float, u: float) -> float:
    """0.5 s of the tank by 50 Euler steps, the level clamped at 0 (the real tank empties)."""
    for _ in range(50):
        x = max(x + 0.01 * (-np.sqrt(max(x, 0.0)) + u), 0.0)
    return x


def _run(ctrl: NMPCController, r: float, x: float, steps: int) -> list[float]:
    xs = []
    for _ in range(steps):
        x = _plant(x, ctrl.make_step([x], [r])[0])
        xs.append(x)
    return xs


def test_rk4_leaves_the_domain_near_the_boundary():
    """The measured cause: RK4 (h = 0.05) of −√x + u evaluates √ of a negative stage."""
    ctrl = _controller()
    F = ctrl.ocp.step_fn
    assert np.isfinite(float(F([1.0, 0.0], [1.0], [])[0]))
    assert np.isnan(float(F([9.55e-5, 0.0], [8.17e-3], [])[0]))  # x + h·k3 < 0 in stage 4
    assert np.isnan(float(F([0.01, 0.0], [0.0], [])[0]))  # an emptying tank, u = 0


@pytest.mark.parametrize("formulation", ["condensed", "sparse", "structured"])
@pytest.mark.parametrize(("r", "x0"), [(0.0, 1.0), (2.0, 0.0)])
def test_rti_answers_at_the_domain_boundary(formulation, r, x0):
    """Set-point 0 (the boundary, infinite slope of √x) and a start from the empty tank.

    Before the ordered guess candidates: 35 of 200 steps answered at r = 0 (none of the last
    50), and a LinAlgError in the constructor at x0 = 0.
    """
    ctrl = _controller(formulation=formulation, x0=x0)
    xs = _run(ctrl, r, x0, 100)
    tail = ctrl.log[-50:]
    assert all(rec.source == "qp" for rec in tail)
    assert all(rec.status in (SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE)
               for rec in tail)
    assert max(abs(v - r) for v in xs[-50:]) < 0.01
    if r == 0.0:
        assert ctrl.reseeds > 0  # the boundary was met, and the guess recovered


def test_reseed_candidates_use_the_last_finite_point_when_the_estimate_is_outside():
    """An estimate where no guess from it has a finite linearisation: the last finite one."""
    ctrl = _controller()
    _run(ctrl, 0.5, 1.0, 3)
    anchor_Z = ctrl._anchor[0].copy()
    ctrl.estimator.reset(x0=[-0.2])  # outside the domain: every guess from it is NaN
    ctrl.prepare()
    built = ctrl._prepared[0]
    assert built is not None
    np.testing.assert_array_equal(ctrl.trajectory[0][0], anchor_Z[0])  # its own first node
    u = ctrl.feedback([0.3], [0.5])  # the estimate enters as δz0
    assert ctrl.log[-1].source == "qp" and 0.0 <= u[0] <= 2.0


def test_sqp_steps_are_shortened_and_never_applied_as_numerical_error():
    """SQP at set-point 0: answers in the transient, honest statuses at the boundary.

    The optimum of the NLP lies on the domain boundary; at the estimate near it no SQP iterate
    satisfies the dynamics, so the controller falls back (before: 0 of 200 steps answered).
    """
    ctrl = _controller(solver="sqp")
    _run(ctrl, 0.0, 1.0, 40)
    answered = [rec for rec in ctrl.log if rec.source == "qp"]
    assert len(answered) >= 30
    assert all(rec.status in (SolverStatus.SOLVED, SolverStatus.MAX_ITER) for rec in answered)
    assert all(rec.primal_residual <= ctrl.fallback.max_primal_residual for rec in answered)


def test_state_bounds_declaring_the_domain_let_sqp_and_ipopt_converge():
    for solver in ("sqp", "ipopt"):
        ctrl = _controller(solver=solver, state_bounds=([0.01], [np.inf]))
        xs = _run(ctrl, 0.0, 1.0, 40)
        assert all(rec.source == "qp" and rec.status is SolverStatus.SOLVED
                   for rec in ctrl.log[-20:]), solver
        assert abs(xs[-1] - 0.01) < 1e-3, solver


def test_ipopt_outside_the_domain_reports_numerical_error_and_falls_back():
    ctrl = _controller(solver="ipopt")
    xs = _run(ctrl, 0.0, 1.0, 3)
    assert all(rec.status is SolverStatus.NUMERICAL_ERROR for rec in ctrl.log)
    assert all(rec.source in ("shifted_plan", "hold") for rec in ctrl.log)
    assert np.isfinite(xs).all()


def test_offset_free_kinds_at_the_boundary():
    """x0 = 0: the Jacobian of √x is infinite; no kind is testable there (was LinAlgError)."""
    assert offset_free_kinds(_model(), 0.5, np.zeros(1), np.zeros(1), substeps=10) == []
    kinds = offset_free_kinds(_model(), 0.5, np.ones(1), np.ones(1), substeps=10)
    assert kinds == ["output", "input"]


def test_ekf_holds_an_estimate_where_only_the_integrator_leaves_the_domain():
    ekf = DisturbanceEKF(_model(), 0.5, "output", x0=[9.55e-5], substeps=10)
    z = ekf.correct(np.array([9.55e-5]))
    P = ekf.P
    zp = ekf.predict(np.array([8.17e-3]))  # RK4 NaN, f(x̂, u) finite
    np.testing.assert_array_equal(zp, z)
    np.testing.assert_allclose(ekf.P, P + ekf.Q)
    z2 = ekf.correct(np.array([5e-5]))  # the measurement still moves the estimate
    assert z2[0] + z2[1] < z[0] + z[1]
    # a corrected estimate outside the model's domain (√ of a negative x): the prior
    ekf2 = DisturbanceEKF(_model(), 0.5, "output", x0=[0.01], substeps=10, P0=[1.0, 1e-9])
    prior = ekf2.z_hat
    assert ekf2.correct(np.array([-0.5]))[0] < 0.0
    np.testing.assert_allclose(ekf2.predict(np.array([0.0])), prior)


def test_general_ocp_rebuilds_its_warm_start_after_a_failure():
    """The general OCP (here: scaling) re-seeds its own warm start too (before: 2 of 200).

    Its QP takes the estimate as a parameter (no δz0 of another point), so at the boundary,
    where the RK4 step is not defined at the estimate, it still falls back (measured: 30 of the
    first 32 steps answered, none after step 40; experiments/nmpc_domain).
    """
    ctrl = _controller(scaling="auto")
    _run(ctrl, 0.0, 1.0, 32)
    assert sum(rec.source == "qp" for rec in ctrl.log) >= 28
