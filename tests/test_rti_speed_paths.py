"""The fast paths of the RTI step compute what the reference code computes.

The compiled condensing against the NumPy condensing, the gathered input terms against the
dense products, the expanded linearisation against the MX map, one residual kernel shared by
the QPs of successive steps against each problem's own NumPy residuals, and the direct DAQP
call against qpsolvers' own.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpc_casadi.core.constraints import InputConstraints, SoftOutputConstraints
from mpc_casadi.core.model import Model
from mpc_casadi.nmpc import NMPCController, NMPCSettings, _condense_kernel
from mpc_casadi.qp import _residual_kernel
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends, make_backend


def _pendulum() -> Model:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 0.3 * x[1] + u[0])
    return Model(x, u, f, x[0:1], name="pendulum")


def _controller(N: int = 12, Nc: int = 4, **kw) -> NMPCController:
    s = NMPCSettings(Np=N, Nc=Nc, dt=0.1, output_weight=1.0, du_weight=0.5, solver="rti",
                     **kw.pop("settings", {}))
    c = InputConstraints(u_min=-2.0, u_max=2.0, du_min=-0.5, du_max=0.5)
    return NMPCController(_pendulum(), s, c, x0=[0.3, 0.0], record=True, **kw)


def _perturbed_lin(ctrl: NMPCController, seed: int):
    rng = np.random.default_rng(seed)
    Z = ctrl._Z + 0.05 * rng.standard_normal(ctrl._Z.shape)
    U = ctrl._U + 0.3 * rng.standard_normal(ctrl._U.shape)
    return ctrl.ocp.linearize(Z, U, ctrl._P)


CASES = [
    {},
    {"Nc": 1},
    {"N": 9, "Nc": 9, "settings": {"state_weight": 0.2}},
    {"state_bounds": ([-1.0, -np.inf], [1.0, 2.0]),
     "output_constraints": SoftOutputConstraints(y_min=[-0.8], y_max=[0.8], penalty=5.0)},
]


@pytest.mark.skipif(_condense_kernel.load() is None, reason="no C compiler")
@pytest.mark.parametrize("case", CASES)
def test_compiled_condensing_equals_numpy(case):
    case = dict(case)
    N, Nc = case.pop("N", 12), case.pop("Nc", 4)
    ctrl = _controller(N, Nc, **case)
    ocp = ctrl.ocp
    for seed in range(3):
        lin = _perturbed_lin(ctrl, seed)
        u_prev = np.array([0.4])
        fast = ocp.condensed(lin, u_prev)
        kernel = ocp._ckernel
        assert kernel  # the compiled path ran
        ocp._ckernel = False
        try:
            ref = ocp.condensed(lin, u_prev)
        finally:
            ocp._ckernel = kernel
        for name in ("P", "q0", "Qz", "Qr", "G", "h0", "Hz"):
            a, b = getattr(fast, name), getattr(ref, name)
            assert (a is None) == (b is None), name
            if a is not None:
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * (1 + np.abs(b).max()))
        for a, b in zip(fast.cond, ref.cond, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)
        np.testing.assert_array_equal(fast.P, fast.P.T)  # exactly symmetric


@pytest.mark.skipif(_condense_kernel.load() is None, reason="no C compiler")
def test_kernel_input_terms_equal_numpy_exactly():
    ctrl = _controller(10, 6)
    ocp = ctrl.ocp
    rng = np.random.default_rng(5)
    for seed in range(3):
        lin = _perturbed_lin(ctrl, seed)
        U, up = 3.0 * rng.standard_normal(lin.U.shape), rng.standard_normal(1)
        ocp.condensed(lin, up)  # builds the kernel
        out = ocp._ckernel.run(lin.A, lin.B, lin.defects, lin.C, lin.y, lin.Z, U, up)
        base = ocp._ckernel.run(lin.A, lin.B, lin.defects, lin.C, lin.y, lin.Z)
        assert len(out) == 8 and len(base) == 7
        g, h = ocp._input_terms(U, up)
        np.testing.assert_array_equal(out[4], base[4] + g)  # the same additions, in C
        np.testing.assert_array_equal(out[7], h)


def test_condensing_kernel_refuses_non_finite_data():
    lib = _condense_kernel.load()
    if lib is None:
        pytest.skip("no C compiler")
    ctrl = _controller()
    lin = _perturbed_lin(ctrl, 0)
    ctrl.ocp.condensed(lin, np.zeros(1))
    A = lin.A.copy()
    A[3, 0, 1] = np.nan
    assert ctrl.ocp._ckernel.run(A, lin.B, lin.defects, lin.C, lin.y, lin.Z) is None


def test_gathered_input_terms_equal_dense_products():
    ctrl = _controller(10, 6)
    ocp = ctrl.ocp
    assert ocp._in_index is not None
    rng = np.random.default_rng(2)
    for _ in range(10):
        U, up = 3.0 * rng.standard_normal((6, 1)), rng.standard_normal(1)
        g, h = ocp._input_terms(U, up)
        idx, ocp._in_index = ocp._in_index, None
        try:
            g_ref, h_ref = ocp._input_terms(U, up)
        finally:
            ocp._in_index = idx
        np.testing.assert_array_equal(g, g_ref)
        np.testing.assert_array_equal(h, h_ref)


def test_expanded_linearisation_equals_the_mx_map():
    ctrl = _controller()
    ocp = ctrl.ocp
    assert ocp.linearize_fn.is_a("SXFunction")
    rng = np.random.default_rng(3)
    Z = rng.standard_normal((ocp.N + 1, ocp.nz))
    U = rng.standard_normal((ocp.N, ocp.nu))
    args = (Z.T, U.T, np.zeros((0, ocp.N + 1)))
    Zs, Us = ca.MX.sym("Z", ocp.nz, ocp.N + 1), ca.MX.sym("U", ocp.nu, ocp.N)
    Ps = ca.MX.sym("P", 0, ocp.N + 1)
    zf, A, B = ocp.jac_map(Zs[:, : ocp.N], Us, Ps[:, : ocp.N])
    y, C = ocp.out_map(Zs[:, 1:], Ps[:, 1:])
    ref = ca.Function("ref", [Zs, Us, Ps],
                      [ca.vertcat(*(ca.vec(ca.densify(v)) for v in (zf, A, B, y, C)))])
    N, nz, nu, ny = ocp.N, ocp.nz, ocp.nu, ocp.ny
    ends = np.cumsum([nz * N, nz * nz * N, nz * nu * N, ny * N, ny * nz * N])
    zf_, A_, B_, y_, C_ = np.split(np.asarray(ref(*args)).reshape(-1), ends[:-1])

    def blocks(v, rows, cols):  # the map's [M_0 … M_{N−1}] (column-major) as (N, rows, cols)
        return v.reshape(N, cols, rows).transpose(0, 2, 1).reshape(-1)

    expected = np.concatenate([zf_, blocks(A_, nz, nz), blocks(B_, nz, nu), y_,
                               blocks(C_, ny, nz)])
    np.testing.assert_array_equal(np.asarray(ocp.linearize_fn(*args)).reshape(-1), expected)
    # linearize's unpacked blocks are the map's Jacobians of each interval
    Um = U[: ocp.Nc]
    lin = ocp.linearize(Z, Um)
    zf_n, A_n, B_n = (np.asarray(v) for v in ocp.jac_map(Z[:N].T, Um[ocp.cidx].T,
                                                          np.zeros((0, N))))
    y_n, C_n = (np.asarray(v) for v in ocp.out_map(Z[1:].T, np.zeros((0, N))))
    for i in (0, 3, N - 1):
        np.testing.assert_array_equal(lin.A[i], A_n[:, i * nz : (i + 1) * nz])
        np.testing.assert_array_equal(lin.B[i], B_n[:, i * nu : (i + 1) * nu])
        np.testing.assert_array_equal(lin.C[i], C_n[:, i * nz : (i + 1) * nz])
        np.testing.assert_array_equal(lin.y[i], y_n[:, i])
        np.testing.assert_array_equal(lin.defects[i], zf_n[:, i] - Z[i + 1])


@pytest.mark.skipif(_residual_kernel.load() is None, reason="no C compiler")
def test_one_residual_kernel_serves_every_step():
    ctrl = _controller()
    y = np.array([0.3])
    for _ in range(6):
        ctrl.make_step(y, np.array([0.0]))
        y = y * 0.9
    probs = ctrl.solved_problems()
    kernels = {id(p._kernel()) for p in probs}
    assert len(kernels) == 1  # one kernel, rebound to each step's matrices
    rng = np.random.default_rng(4)
    for p in reversed(probs):  # older problems after newer ones: rebinding is needed
        x = rng.standard_normal(p.n)
        z = np.abs(rng.standard_normal(p.m_ineq))
        res, ref = p.residuals(x, z), p._residuals_numpy(x, z, None, None)
        for name in ("primal", "dual", "gap", "objective", "complementarity", "primal_scale"):
            assert getattr(res, name) == pytest.approx(getattr(ref, name), rel=1e-12, abs=1e-14)


@pytest.mark.skipif("qpsolvers:daqp" not in available_backends(), reason="daqp not installed")
def test_direct_daqp_call_equals_qpsolvers():
    import qpsolvers

    from mpc_casadi.qp.solvers.qpsolvers_ import _without_empty_blocks

    rng = np.random.default_rng(6)
    for trial in range(40):
        n = int(rng.integers(1, 8))
        M = rng.standard_normal((n, n))
        kw = {"P": M @ M.T + 0.1 * np.eye(n), "q": rng.standard_normal(n)}
        if trial % 2:
            kw.update(G=rng.standard_normal((4, n)), h=rng.random(4))
        if trial % 3 == 0 and n > 1:
            kw.update(A=rng.standard_normal((1, n)), b=np.array([0.1]))
        if trial % 4 == 1:
            kw.update(lb=-rng.random(n), ub=rng.random(n))
        p = QPProblem(**kw)
        sol = make_backend("qpsolvers:daqp", p).solve()
        ref = qpsolvers.solve_problem(_without_empty_blocks(p), solver="daqp")
        assert sol.status.has_iterate == bool(ref.found)
        if ref.found:
            np.testing.assert_array_equal(sol.x, ref.x)
            if p.G is not None:
                np.testing.assert_array_equal(sol.z, ref.z)
            assert sol.iterations >= 0


@pytest.mark.parametrize("kind", ["input", "output"])
def test_ekf_fused_updates_equal_the_matrix_formulas(kind):
    from mpc_casadi.nmpc import DisturbanceEKF

    ekf = DisturbanceEKF(_pendulum(), 0.1, kind, x0=[0.2, -0.1])
    rng = np.random.default_rng(7)
    for _ in range(5):
        z0, P0 = ekf._z.copy(), ekf._P.copy()
        u = rng.standard_normal(1)
        zf, A, _ = (np.asarray(v, dtype=float) for v in ekf._step(z0, u))
        ekf.predict(u)
        np.testing.assert_allclose(ekf._z, zf.reshape(-1), rtol=1e-14, atol=1e-15)
        Pp = A @ P0 @ A.T + ekf.Q
        np.testing.assert_allclose(ekf._P, 0.5 * (Pp + Pp.T), rtol=1e-12, atol=1e-15)
        z1, P1 = ekf._z.copy(), ekf._P.copy()
        yh, C = (np.asarray(v, dtype=float) for v in ekf._out(z1))
        yh = yh.reshape(-1)
        y = yh + 0.05 * rng.standard_normal(yh.shape)
        ekf.correct(y)
        K = np.linalg.solve(C @ P1 @ C.T + ekf.R, (P1 @ C.T).T).T
        IKC = np.eye(z1.size) - K @ C
        Pc = IKC @ P1 @ IKC.T + K @ ekf.R @ K.T
        np.testing.assert_allclose(ekf._z, z1 + K @ (y - yh), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(ekf._P, 0.5 * (Pc + Pc.T), rtol=1e-10, atol=1e-14)


def test_ekf_checked_updates_equal_the_plain_ones():
    """With a plausibility range the EKF's updates also return what _adopt checks (one call):
    the estimates are the plain updates' bit for bit, and an implausible one is refused."""
    from mpc_casadi.nmpc import DisturbanceEKF

    plain = DisturbanceEKF(_pendulum(), 0.1, "input", x0=[0.2, -0.1])
    checked = DisturbanceEKF(_pendulum(), 0.1, "input", x0=[0.2, -0.1])
    checked.set_plausible_output([-50.0], [50.0])
    rng = np.random.default_rng(11)
    for _ in range(8):
        u = rng.standard_normal(1)
        for ekf in (plain, checked):
            ekf.predict(u)
        y = checked.predicted_output() + 0.05 * rng.standard_normal(1)
        for ekf in (plain, checked):
            ekf.correct(y)
        np.testing.assert_array_equal(checked._z, plain._z)
        np.testing.assert_array_equal(checked._P, plain._P)
        np.testing.assert_array_equal(checked._P, checked._P.T)
        np.testing.assert_array_equal(checked.predicted_output(), plain.predicted_output())
    z_before = checked._z.copy()
    checked.set_plausible_output([-1e-3], [1e-3])  # the next estimate's output is outside
    checked.correct(checked.predicted_output() + 0.5)
    assert checked.rejected_updates == 1 and checked.recovering
    np.testing.assert_array_equal(checked._z, z_before)
