"""NMPC anchors: on a linear model, RTI and SQP give the linear MPCController's ΔU (same OCP)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import settings_for

from mpc_casadi import FallbackSettings, InputConstraints, MPCController, MPCSettings
from mpc_casadi.core.quiet import c_stdout_silenced
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.nmpc import DiscreteModel, NMPCController, NMPCSettings
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends, make_backend

#: Agreement of ΔU with the linear controller per backend (interior-point and ADMM solvers stop
#: at their own tolerances; active-set solvers are exact).
DU_TOL: dict[str, float] = {
    "osqp": 1e-6, "proxqp": 1e-6, "qpsolvers:clarabel": 1e-4, "qpsolvers:piqp": 1e-5,
    "qpsolvers:proxqp": 1e-5, "qpsolvers:osqp": 1e-4, "casadi:proxqp": 1e-3,
    "casadi:highs": 1e-4, "casadi:osqp": 1e-6,
}
EXACT_TOL = 1e-8
#: The sparse QP's Hessian is singular (state blocks CᵀQC): DAQP then switches to its proximal
#: point iterations (eps_prox = 1e-6), which stop at about that accuracy (measured 6.6e-7).
SPARSE_DU_TOL: dict[str, float] = {"daqp": 2e-6}
DT = 0.1
N, NC = 12, 4
WEIGHTS = {"du": [1.25, 2.0], "y": [200.0, 600.0]}
TIGHT = InputConstraints(u_min=[-0.3, -0.3], u_max=[0.4, 0.4], du_min=-0.1, du_max=0.12)
LOOSE = InputConstraints(u_min=[-1e3, -1e3], u_max=[1e3, 1e3])


def _supports_equalities(name: str) -> bool:
    """Whether the backend solves a tiny QP like the sparse form: equalities, singular P ⪰ 0."""
    prob = QPProblem(np.diag([1.0, 0.0]), np.array([1.0, -1.0]), A=np.array([[1.0, 1.0]]),
                     b=np.array([0.5]))
    with c_stdout_silenced():
        return make_backend(name, prob, settings_for(name)).solve().status.value == "solved"


@pytest.fixture(scope="module")
def linear_plant():
    return delphin2_linear(variant="paper").discretize(DT)


def _cases(plant, n: int, seed: int):
    """States x_k = A x_{k−1} + B u_{k−1} with u_{k−1} inside the limits, set-points."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x_prev = 0.3 * rng.standard_normal(plant.nx)
        u_prev = rng.uniform(-0.25, 0.35, plant.nu)
        x = plant.A @ x_prev + plant.B @ u_prev
        r = rng.uniform(-1.0, 1.0, plant.ny)
        yield x_prev, x, u_prev, r


def _linear_du(ctrl: MPCController, x_prev, x, u_prev, r) -> tuple[np.ndarray, int]:
    xa = np.concatenate([x - x_prev, ctrl.plant.C @ x])
    prob = ctrl.formulation.problem(xa, r, u_prev)
    sol = make_backend("qpsolvers:quadprog", prob).solve()
    assert sol.status.value == "solved"
    active = 0 if prob.G is None else int(np.sum(prob.G @ sol.x - prob.h > -1e-9))
    return ctrl.formulation.delta_u(sol.x), active


def _nmpc_du(ctrl: NMPCController, x, u_prev, r) -> np.ndarray:
    _, U = ctrl.solve_ocp(x, r, u_prev)
    return (U - np.vstack([u_prev, U[:-1]])).reshape(-1)


@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize("solver", ["rti", "sqp"])
@pytest.mark.parametrize("limits", ["unconstrained", "constrained"])
def test_linear_model_equals_linear_mpc(linear_plant, formulation, solver, limits):
    cons = TIGHT if limits == "constrained" else LOOSE
    lin = MPCController(
        linear_plant, MPCSettings(N, NC, du_weight=WEIGHTS["du"], output_weight=WEIGHTS["y"]),
        cons, backend="qpsolvers:quadprog",
    )
    settings = NMPCSettings(
        Np=N, dt=DT, Nc=NC, du_weight=WEIGHTS["du"], output_weight=WEIGHTS["y"], solver=solver,
        formulation=formulation,
    )
    ctrl = NMPCController(
        DiscreteModel.from_linear(linear_plant), settings, cons, backend="qpsolvers:daqp",
        x0=np.zeros(linear_plant.nx), estimator="state",
    )
    total_active = 0
    for x_prev, x, u_prev, r in _cases(linear_plant, 8, seed=3):
        du_lin, active = _linear_du(lin, x_prev, x, u_prev, r)
        total_active += active
        if limits == "unconstrained":
            xa = np.concatenate([x - x_prev, linear_plant.C @ x])
            np.testing.assert_allclose(du_lin, lin.formulation.unconstrained(xa, r), atol=1e-10)
        np.testing.assert_allclose(_nmpc_du(ctrl, x, u_prev, r), du_lin, rtol=0, atol=EXACT_TOL)
    if limits == "constrained":
        assert total_active >= 8  # the limits really shape the answer
    else:
        assert total_active == 0


def test_output_disturbance_model_at_zero_is_the_same_ocp(linear_plant):
    """The default (output-disturbance) augmentation with d = 0 changes nothing."""
    lin = MPCController(
        linear_plant, MPCSettings(N, NC, du_weight=WEIGHTS["du"], output_weight=WEIGHTS["y"]),
        TIGHT, backend="qpsolvers:quadprog",
    )
    settings = NMPCSettings(Np=N, dt=DT, Nc=NC, du_weight=WEIGHTS["du"],
                            output_weight=WEIGHTS["y"])
    ctrl = NMPCController(DiscreteModel.from_linear(linear_plant), settings, TIGHT,
                          backend="qpsolvers:daqp", x0=np.zeros(linear_plant.nx))
    for x_prev, x, u_prev, r in _cases(linear_plant, 4, seed=5):
        du_lin, _ = _linear_du(lin, x_prev, x, u_prev, r)
        z = np.concatenate([x, np.zeros(linear_plant.ny)])
        np.testing.assert_allclose(_nmpc_du(ctrl, z, u_prev, r), du_lin, atol=EXACT_TOL)


@pytest.mark.parametrize("name", available_backends())
@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
def test_every_backend_gives_the_linear_answer(linear_plant, name, formulation):
    if name == "casadi:proxqp":
        pytest.skip("casadi's proxqp plugin stops early on these QPs (measured ΔU error 3e-2)")
    if formulation == "sparse" and name == "casadi:highs":
        pytest.skip("casadi:highs returns status 'unknown' on the sparse NMPC QP")
    if formulation == "sparse" and not _supports_equalities(name):
        pytest.skip(f"{name} does not solve equality-constrained QPs (the sparse form)")
    lin = MPCController(
        linear_plant, MPCSettings(8, 3, du_weight=WEIGHTS["du"], output_weight=WEIGHTS["y"]),
        TIGHT, backend="qpsolvers:quadprog",
    )
    settings = NMPCSettings(Np=8, dt=DT, Nc=3, du_weight=WEIGHTS["du"],
                            output_weight=WEIGHTS["y"], formulation=formulation)
    # casadi:osqp needs 1.3 s (measured, in process, quiet machine: its iteration cap, "solved
    # inaccurate") on the third sparse QP here: more than the default 0.5 s budget, which the
    # NMPC now applies to every backend; this accuracy anchor runs it without a time limit
    slow = formulation == "sparse" and name == "casadi:osqp"
    with c_stdout_silenced():
        ctrl = NMPCController(
            DiscreteModel.from_linear(linear_plant), settings, TIGHT, backend=name,
            backend_settings=settings_for(name), x0=np.zeros(linear_plant.nx),
            estimator="state", fallback=FallbackSettings(solve_time_periods=0) if slow else None,
        )
        tol = DU_TOL.get(name, EXACT_TOL)
        if formulation == "sparse":
            tol = SPARSE_DU_TOL.get(name, tol)
        for x_prev, x, u_prev, r in _cases(linear_plant, 3, seed=11):
            du_lin, _ = _linear_du(lin, x_prev, x, u_prev, r)
            np.testing.assert_allclose(_nmpc_du(ctrl, x, u_prev, r), du_lin, atol=tol)
