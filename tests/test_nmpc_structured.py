"""The structured NMPC QP: same ΔU as the condensed RTI/SQP and as linear MPC, every backend."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import random_qp, settings_for

from mpc_casadi import InputConstraints, MPCController, MPCSettings, SoftOutputConstraints
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.quiet import c_stdout_silenced
from mpc_casadi.delphin2 import delphin2_linear, delphin2_model
from mpc_casadi.nmpc import DiscreteModel, NMPCController, NMPCSettings
from mpc_casadi.nmpc.structured import (
    AUTO_MOVES_PER_STATE,
    FormulationNotSupportedError,
    StructuredOCP,
    auto_formulation,
)
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends, get_backend, make_backend, structured_backends
from mpc_casadi.qp.staged import StagedQP, StageStructure

DT = 0.1
N, NC = 12, 4
WEIGHTS = {"du": [1.25, 2.0], "y": [200.0, 600.0]}
TIGHT = InputConstraints(u_min=[-0.3, -0.3], u_max=[0.4, 0.4], du_min=-0.1, du_max=0.12)
LOOSE = InputConstraints(u_min=[-1e3, -1e3], u_max=[1e3, 1e3])

#: ΔU agreement per backend on the structured QP (interior point / ADMM stop at tolerances).
STRUCT_TOL = {"hpipm": 1e-7, "osqp": 1e-6, "qpsolvers:clarabel": 1e-4, "qpsolvers:piqp": 1e-5,
              "qpsolvers:osqp": 1e-4, "qpsolvers:proxqp": 1e-5}
#: Backends that take the structured QP's sparse data as it is.
SPARSE_BACKENDS = [b for b in structured_backends() + available_backends()
                   if b in STRUCT_TOL and (b == "hpipm" or get_backend(b).accepts_sparse)]


@pytest.fixture(scope="module")
def linear_plant():
    return delphin2_linear(variant="paper").discretize(DT)


def _cases(plant, n: int, seed: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x_prev = 0.3 * rng.standard_normal(plant.nx)
        u_prev = rng.uniform(-0.25, 0.35, plant.nu)
        x = plant.A @ x_prev + plant.B @ u_prev
        yield x_prev, x, u_prev, rng.uniform(-1.0, 1.0, plant.ny)


def _linear_du(ctrl, x_prev, x, u_prev, r):
    xa = np.concatenate([x - x_prev, ctrl.plant.C @ x])
    sol = make_backend("qpsolvers:quadprog", ctrl.formulation.problem(xa, r, u_prev)).solve()
    assert sol.status.value == "solved"
    return ctrl.formulation.delta_u(sol.x)


def _nmpc_du(ctrl, x, u_prev, r):
    _, U = ctrl.solve_ocp(x, r, u_prev)
    return (U - np.vstack([u_prev, U[:-1]])).reshape(-1)


@pytest.mark.parametrize("backend", SPARSE_BACKENDS)
@pytest.mark.parametrize("solver", ["rti", "sqp"])
@pytest.mark.parametrize("limits", ["unconstrained", "constrained"])
def test_structured_on_a_linear_model_equals_linear_mpc(linear_plant, backend, solver, limits):
    cons = TIGHT if limits == "constrained" else LOOSE
    lin = MPCController(
        linear_plant, MPCSettings(N, NC, du_weight=WEIGHTS["du"], output_weight=WEIGHTS["y"]),
        cons, backend="qpsolvers:quadprog",
    )
    settings = NMPCSettings(Np=N, dt=DT, Nc=NC, du_weight=WEIGHTS["du"],
                            output_weight=WEIGHTS["y"], solver=solver, formulation="structured")
    with c_stdout_silenced():
        ctrl = NMPCController(DiscreteModel.from_linear(linear_plant), settings, cons,
                              backend=backend, backend_settings=settings_for(backend),
                              x0=np.zeros(linear_plant.nx), estimator="state")
        assert ctrl.formulation == "structured"
        for x_prev, x, u_prev, r in _cases(linear_plant, 4, seed=3):
            np.testing.assert_allclose(_nmpc_du(ctrl, x, u_prev, r),
                                       _linear_du(lin, x_prev, x, u_prev, r),
                                       atol=STRUCT_TOL[backend])


def _delphin2(formulation: str, backend: str, Nc: int, **kw):
    model = delphin2_model()
    c = InputConstraints(u_min=-10.0, u_max=10.0, du_min=-0.3, du_max=0.3)
    s = NMPCSettings(Np=25, dt=DT, Nc=Nc, du_weight=1.25, output_weight=[200.0, 200.0][: model.ny],
                     formulation=formulation, **kw)
    return NMPCController(model, s, c, backend=backend, x0=np.zeros(model.nx))


@pytest.mark.parametrize("Nc", [6, 25])
def test_structured_rti_closed_loop_equals_condensed_on_delphin2(Nc):
    """Nonlinear model, rate and amplitude limits active: the same RTI step every time."""
    ref = _delphin2("condensed", "qpsolvers:quadprog", Nc)
    new = _delphin2("structured", "hpipm", Nc)
    model = ref.model
    x = np.zeros(model.nx)
    r = np.array([1.0, 0.0][: model.ny])
    from mpc_casadi.sim.simulator import Simulator

    sim = Simulator(model, DT, x0=x)
    y = sim.measure()
    worst, active = 0.0, 0
    for _ in range(15):
        u_ref = ref.make_step(y, r)
        u_new = new.make_step(y, r)
        worst = max(worst, float(np.max(np.abs(u_ref - u_new))))
        active += int(np.any(np.abs(np.abs(ref.log[-1].du_applied) - 0.3) < 1e-9))
        assert new.log[-1].status.value == "solved"
        y = sim.make_step(u_ref)
    assert worst <= 1e-6
    assert active >= 1  # the rate limit shaped the answer


def test_auto_rule_and_refusals():
    assert auto_formulation(400, 8, 8, 2, False) == "condensed"
    assert auto_formulation(50, 50, 8, 2, False) == "condensed"
    assert auto_formulation(100, 100, 8, 2, False) == "structured"
    assert auto_formulation(200, 200, 8, 2, True) == "condensed"
    assert auto_formulation(25, 4, 8, 2, False, True) == "condensed"  # HPIPM direct
    assert auto_formulation(50, 50, 8, 2, False, True) == "condensed"
    assert auto_formulation(200, 200, 8, 2, False, True) == "structured"
    assert auto_formulation(200, 200, 8, 2, True, True) == "condensed"
    model = delphin2_model()
    nz_nu = model.nx + model.ny + model.nu  # output-disturbance augmentation
    Nc = int(AUTO_MOVES_PER_STATE * nz_nu / model.nu) + 1
    s = NMPCSettings(Np=Nc, dt=DT, Nc=Nc, formulation="auto")
    ctrl = NMPCController(model, s, x0=np.zeros(model.nx))
    assert ctrl.formulation == "structured" and ctrl.backend_name in ("hpipm", "osqp")
    s = NMPCSettings(Np=Nc, dt=DT, Nc=Nc, formulation="auto")
    ctrl = NMPCController(model, s, x0=np.zeros(model.nx), backend="qpsolvers:quadprog")
    assert ctrl.formulation == "condensed"
    assert _delphin2("auto", None, 25).formulation == "condensed"  # the size rule, direct or not
    assert _delphin2("auto", "osqp", 25).formulation == "condensed"  # the size rule
    # "auto" is the default: chosen by size without being asked for
    assert NMPCSettings(Np=10, dt=DT).formulation == "auto"
    assert NMPCController(model, NMPCSettings(Np=Nc, dt=DT, Nc=Nc),
                          x0=np.zeros(model.nx)).formulation == "structured"
    assert NMPCController(model, NMPCSettings(Np=50, dt=DT, Nc=8),
                          x0=np.zeros(model.nx)).formulation == "condensed"
    soft = SoftOutputConstraints(y_min=[-5.0, -5.0], y_max=[5.0, 5.0], penalty=1e3)
    s = NMPCSettings(Np=10, dt=DT, Nc=10, formulation="structured")
    with pytest.raises(FormulationNotSupportedError, match="not supported by formulation"):
        NMPCController(model, s, x0=np.zeros(model.nx), output_constraints=soft)
    if "hpipm" in structured_backends():
        with pytest.raises(FormulationNotSupportedError, match="stage-structured"):
            _delphin2("condensed", "hpipm", 4)
        with pytest.raises(ValidationError, match="StagedQP"):
            make_backend("hpipm", random_qp(0))


def test_compiled_structured_preparation_gives_the_same_qp():
    plain = _delphin2("structured", "osqp", 4)
    so = StructuredOCP(plain.ocp, compile=True)
    if shutil.which("gcc"):
        assert so.prepare_fn.class_name() == "External"  # really generated C
    Z, U = plain.trajectory
    U = U + 0.3
    a = plain.structured.subproblem(Z, U, U[0] - 0.1)
    b = so.subproblem(Z, U, U[0] - 0.1)
    for x, y in ((a.P, b.P), (a.A, b.A)):
        np.testing.assert_allclose(x.toarray(), y.toarray(), atol=1e-12)
    for x, y in ((a.q0, b.q0), (a.b0, b.b0), (a.Qr, b.Qr), (a.lb, b.lb), (a.ub, b.ub)):
        np.testing.assert_allclose(x, y, atol=1e-12)


def test_sparse_qpproblem_residuals_and_densified_backends():
    dense = random_qp(4, n=7)
    sparse = QPProblem(sp.csc_matrix(dense.P), dense.q, sp.csc_matrix(dense.G), dense.h,
                       sp.csc_matrix(dense.A), dense.b, dense.lb, dense.ub)
    assert sparse.is_sparse and not dense.is_sparse
    ref = make_backend("qpsolvers:quadprog", dense).solve()
    r1 = dense.residuals(ref.x, ref.z, ref.y, ref.z_box)
    r2 = sparse.residuals(ref.x, ref.z, ref.y, ref.z_box)
    assert r1.primal == pytest.approx(r2.primal, abs=1e-14)
    assert r1.dual == pytest.approx(r2.dual, abs=1e-12)
    for name in ("qpsolvers:quadprog", "osqp", "hildreth"):
        be = make_backend(name, sparse)
        assert be.problem.is_sparse == get_backend(name).accepts_sparse
        sol = be.solve()
        assert sol.status.value == "solved", name
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-5)
    with pytest.raises(ValidationError, match="NaN"):
        QPProblem(sp.csc_matrix([[1.0, np.nan], [np.nan, 1.0]]), [0.0, 0.0])


def test_stage_structure_is_checked():
    with pytest.raises(DimensionError, match="last stage"):
        StageStructure((0, 2), (1, 1), np.zeros(2, int), np.zeros(0, int))
    with pytest.raises(DimensionError, match="dynamics rows"):
        StageStructure((0, 2), (1, 0), np.zeros(1, int), np.zeros(0, int))
    st = StageStructure((0, 2), (1, 0), np.zeros(2, int), np.zeros(0, int), convex=True)
    qp = StagedQP(np.eye(3), np.ones(3), A=np.array([[1.0, -1, 0], [0.5, 0, -1]]),
                  b=np.zeros(2), stages=st)
    assert qp.is_convex() and st.n == 3 and st.ng() == [0, 0]


def test_casadi_condensing_reproduces_the_numpy_condensing():
    from mpc_casadi.nmpc.condensing import CasadiCondensing

    ctrl = _delphin2("condensed", "qpsolvers:quadprog", 5)
    ocp = ctrl.ocp
    Z, U = ctrl.trajectory
    rng = np.random.default_rng(1)
    U = U + 0.5 * rng.standard_normal(U.shape)
    Z = Z + 0.01 * rng.standard_normal(Z.shape)
    cond = CasadiCondensing.build(ocp, Z, U, U[0])
    assert cond is not None
    U2 = U + 0.2
    ref = ocp.condensed(ocp.linearize(Z, U2), U2[0] - 0.1)
    new = cond.subproblem(Z, U2, U2[0] - 0.1)
    for name in ("P", "q0", "Qz", "Qr", "G", "h0"):
        np.testing.assert_allclose(getattr(new, name), getattr(ref, name), rtol=1e-10,
                                   atol=1e-10)
    dz0, r = 0.01 * rng.standard_normal(ocp.nz), np.array([0.5, -0.1])
    x = rng.standard_normal(ocp.n_du)
    for a, b in zip(new.step(x, dz0), ref.step(x, dz0), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-10)
    np.testing.assert_allclose(new.vectors(dz0, r)["q"], ref.vectors(dz0, r)["q"], atol=1e-10)
    # features it does not model: the reference stays in use
    soft = SoftOutputConstraints(y_min=[-5.0, -5.0], y_max=[5.0, 5.0], penalty=1e3)
    model = delphin2_model()
    s = NMPCSettings(Np=10, dt=DT, Nc=3)
    with_soft = NMPCController(model, s, x0=np.zeros(model.nx), output_constraints=soft)
    Zs, Us = with_soft.trajectory
    assert CasadiCondensing.build(with_soft.ocp, Zs, Us, Us[0]) is None


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_compiled_rti_closed_loop_equals_the_default_rti():
    """compile=True: the generated-C condensing; same inputs as the numpy RTI, step by step."""
    from mpc_casadi.sim.simulator import Simulator

    ref = _delphin2("condensed", "qpsolvers:quadprog", 4)
    model = ref.model
    c = ref.constraints
    s = NMPCSettings(Np=25, dt=DT, Nc=4, du_weight=1.25, output_weight=[200.0, 200.0],
                     compile=True)
    fast = NMPCController(model, s, c, backend="qpsolvers:quadprog", x0=np.zeros(model.nx))
    assert fast.condensing is not None
    assert fast.condensing.prepare_fn.class_name() == "External"
    sim = Simulator(model, DT, x0=np.zeros(model.nx))
    y, r = sim.measure(), np.array([1.0, 0.0])
    for _ in range(12):
        u_ref, u_new = ref.make_step(y, r), fast.make_step(y, r)
        np.testing.assert_allclose(u_new, u_ref, atol=1e-9)
        y = sim.make_step(u_ref)


def _chain_qp(seed: int, diag: float) -> StagedQP:
    """A random 3-stage QP ``[u_0, x_1, u_1, x_2, x_3]`` with a non-unit x_{k+1} diagonal."""
    rng = np.random.default_rng(seed)
    nx, nu = 2, 1
    st = StageStructure((0, nx, nx, nx), (nu, nu, 0, 0), np.repeat(np.arange(3), nx),
                        np.zeros(0, int), convex=True)
    n = st.n
    off = {"u0": 0, "x1": 1, "u1": 3, "x2": 4, "x3": 6}
    A = np.zeros((3 * nx, n))
    for k, (xs, us, xn) in enumerate(((None, "u0", "x1"), ("x1", "u1", "x2"), ("x2", None, "x3"))):
        r = slice(k * nx, (k + 1) * nx)
        if xs:
            A[r, off[xs] : off[xs] + nx] = rng.standard_normal((nx, nx))
        if us:
            A[r, off[us] : off[us] + nu] = rng.standard_normal((nx, nu))
        A[r, off[xn] : off[xn] + nx] = diag * np.eye(nx)
    blocks = [rng.standard_normal((s, s)) for s in (nu, nx, nu, nx, nx)]
    P = sp.block_diag([b @ b.T + 0.1 * np.eye(b.shape[0]) for b in blocks], format="csc")
    lb = np.full(n, -np.inf)
    ub = np.full(n, np.inf)
    lb[0], ub[0] = -0.2, 0.3  # two-sided bound on u_0
    ub[3] = 0.1  # one-sided bound on u_1
    lb[5] = -1.0  # one-sided bound on a state
    return StagedQP(P, rng.standard_normal(n), A=sp.csc_matrix(A),
                    b=rng.standard_normal(3 * nx), lb=lb, ub=ub, stages=st)


@pytest.mark.skipif("hpipm" not in structured_backends(), reason="needs CasADi's HPIPM")
@pytest.mark.parametrize("diag", [-1.0, 2.5])
def test_direct_hpipm_equals_the_plugin_and_quadprog_with_its_own_residuals(diag):
    """HPIPM called directly: same x as the conic plugin and quadprog, duals that pass."""
    from mpc_casadi.qp.solvers import _hpipm_kernel
    from mpc_casadi.qp.solvers.hpipm_ import HpipmSettings

    if _hpipm_kernel.library() is None:
        pytest.skip("no C compiler or no HPIPM headers in the CasADi wheel")
    solved = 0
    for seed in range(5):
        qp = _chain_qp(seed, diag)
        ref = make_backend("qpsolvers:quadprog", qp).solve()
        plug = make_backend("hpipm", qp, HpipmSettings(direct=False)).solve()
        sol = make_backend("hpipm", qp, HpipmSettings(direct=True)).solve()
        assert sol.info.get("hpipm_call") == "direct"
        if ref.status.value != "solved":  # an infeasible draw is never called solved
            assert not sol.status.has_iterate
            continue
        solved += 1
        assert sol.status.value == plug.status.value == "solved"
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-8)
        np.testing.assert_allclose(sol.x, plug.x, atol=1e-8)
        # the C residuals equal the NumPy ones, also for other multipliers and a NaN
        rng = np.random.default_rng(seed)
        cases = [(sol.x, sol.y, sol.z_box), (sol.x, None, None),
                 (sol.x + 0.1, rng.standard_normal(qp.m_eq), rng.standard_normal(qp.n)),
                 (sol.x, sol.y, np.where(np.arange(qp.n) == 2, np.nan, sol.z_box))]
        be = make_backend("hpipm", qp)
        lb, ub = qp.lb, qp.ub
        for x, y, z in cases:
            mine = be._map.residuals(qp, lb, ub, x, np.zeros(qp.m_eq) if y is None else y, z)
            ref_r = qp.residuals(x, None, y, z)
            for name in ("primal", "dual", "gap", "objective", "complementarity", "sign",
                         "primal_scale", "dual_scale", "gap_scale"):
                a, b = getattr(mine, name), getattr(ref_r, name)
                if np.isnan(b):
                    assert np.isnan(a), name
                else:
                    assert a == pytest.approx(b, rel=1e-12, abs=1e-12), name
        bad = be._map.residuals(qp, lb, ub, np.full(qp.n, np.nan), sol.y, sol.z_box)
        assert bad.primal == np.inf and bad.dual == np.inf
    assert solved >= 3


@pytest.mark.skipif("hpipm" not in structured_backends(), reason="needs CasADi's HPIPM")
def test_direct_hpipm_partial_condensing_gives_the_same_answer():
    """HPIPM's partial condensing (block_size = 2: 3 stages → 2), two-sided bounds only."""
    from mpc_casadi.qp.solvers import _hpipm_kernel
    from mpc_casadi.qp.solvers.hpipm_ import HpipmSettings

    if _hpipm_kernel.library() is None:
        pytest.skip("no C compiler or no HPIPM headers in the CasADi wheel")
    nu = np.array([1, 1, 0, 0])
    assert HpipmSettings(block_size=2).blocks(nu, True).tolist() == [2, 1]
    assert HpipmSettings(block_size=2).blocks(nu, False) is None
    assert HpipmSettings(condense_tail=True).blocks(nu, True) is None  # 3 blocks of 1
    assert HpipmSettings(condense_tail=True).blocks(np.array([1, 0, 0, 0, 0]), True
                                                    ).tolist() == [1, 3]
    assert HpipmSettings().blocks(np.r_[np.ones(50), 0], True) is None
    done = 0
    for seed in range(5):
        qp = _chain_qp(seed, -1.0)
        lb, ub = qp.lb.copy(), qp.ub.copy()
        lb[3], ub[5] = -0.4, 2.0  # every bound two-sided
        qp = StagedQP(qp.P, qp.q, A=qp.A, b=qp.b, lb=lb, ub=ub, stages=qp.stages)
        ref = make_backend("qpsolvers:quadprog", qp).solve()
        if ref.status.value != "solved":
            continue
        sol = make_backend("hpipm", qp, HpipmSettings(block_size=2)).solve()
        assert sol.status.value == "solved"
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-8)
        done += 1
    assert done >= 3


@pytest.mark.parametrize("estimator", ["output", "input"])
def test_structured_qp_step_equals_the_sparse_qp_step_with_every_term(estimator):
    """Input, state and Δu weights, state bounds, a guess whose disturbance is not constant,
    δz_0 ≠ 0: the structured QP (disturbance as data, rate variables) has the sparse QP's
    minimiser in (δU, δZ)."""
    model = delphin2_model()
    c = InputConstraints(u_min=-10.0, u_max=10.0, du_min=-0.3, du_max=0.3)
    kw = dict(Np=12, dt=DT, Nc=5, du_weight=[1.25, 0.5], output_weight=[200.0, 150.0],
              input_weight=[0.3, 0.1], input_ref=[0.2, -0.1], state_weight=0.5)
    bounds = (np.full(model.nx, -np.inf), np.full(model.nx, 0.35))
    ctrls = {}
    for form in ("structured", "sparse"):
        s = NMPCSettings(formulation=form, **kw)
        ctrls[form] = NMPCController(model, s, c, backend="qpsolvers:quadprog",
                                     x0=np.zeros(model.nx), estimator=estimator,
                                     state_bounds=bounds)
    st, sq = ctrls["structured"], ctrls["sparse"]
    rng = np.random.default_rng(7)
    Z, U = st.trajectory
    U = U + rng.uniform(-0.2, 0.2, U.shape)
    Z = st.ocp.simulate(Z[0] + 0.05 * rng.standard_normal(Z.shape[1]), U)
    Z[:, model.nx:] += 0.02 * rng.standard_normal((Z.shape[0], Z.shape[1] - model.nx))
    u_prev = U[0] - 0.1
    dz0, r = 0.03 * rng.standard_normal(Z.shape[1]), np.array([3.0, -0.5])
    new = st.structured.subproblem(Z, U, u_prev)
    ref = sq.ocp.subproblem(sq.ocp.linearize(Z, U), u_prev)
    active = 0
    for backend in ("qpsolvers:quadprog", "hpipm"):
        if backend == "hpipm" and "hpipm" not in structured_backends():
            continue
        a = make_backend(backend, new.problem(dz0, r)).solve()
        # the sparse QP's disturbance block has no curvature with an input disturbance
        # (quadprog needs P ≻ 0): PIQP, an interior point for PSD problems, solves it
        b = make_backend("qpsolvers:piqp", ref.problem(dz0, r), settings_for("qpsolvers:piqp")
                         ).solve()
        assert a.status.value == b.status.value == "solved"
        for x, y in zip(new.step(a.x, dz0), ref.step(b.x, dz0), strict=True):
            np.testing.assert_allclose(x, y, atol=1e-6)
        active += int(np.sum(np.abs(a.z_box) > 1e-8))
    assert active >= 2  # some rate, amplitude or state bound shaped the answer
