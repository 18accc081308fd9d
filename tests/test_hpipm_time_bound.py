"""HPIPM's direct path under a time limit: an iteration cap from its measured cost, in process."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from mpc_casadi.core.status import SolverStatus as S
from mpc_casadi.qp.solvers import make_backend, structured_backends
from mpc_casadi.qp.staged import StagedQP, StageStructure

pytestmark = pytest.mark.skipif("hpipm" not in structured_backends(),
                                reason="needs CasADi's HPIPM")


def _direct_or_skip() -> None:
    from mpc_casadi.qp.solvers import _hpipm_kernel

    if _hpipm_kernel.library() is None:
        pytest.skip("no C compiler or no HPIPM headers in the CasADi wheel")


def ocp_qp(N: int, nx: int, nu: int, seed: int) -> StagedQP:
    """A random OCP-structured QP ``[u_0, x_1, u_1, …, x_N]`` with active input bounds.

    ``x_{k+1} = A_k x_k + B_k u_k`` from ``x_0`` (in ``b``), stage costs ``x'Qx + u'Ru`` and a
    pull towards a far target (the bounds on u become active).
    """
    rng = np.random.default_rng(seed)
    nxk = (0,) + (nx,) * N
    nuk = (nu,) * N + (0,)
    st = StageStructure(nxk, nuk, np.repeat(np.arange(N), nx), np.zeros(0, int), convex=True,
                        key=f"test-ocp-{N}-{nx}-{nu}-{seed}")
    n = st.n
    xoff, uoff, o = [], [], 0
    for k in range(N + 1):
        xoff.append(o)
        o += nxk[k]
        uoff.append(o)
        o += nuk[k]
    A = sp.lil_matrix((N * nx, n))
    b = np.zeros(N * nx)
    x0 = rng.standard_normal(nx)
    for k in range(N):
        r = slice(k * nx, (k + 1) * nx)
        Ak = np.eye(nx) + 0.1 * rng.standard_normal((nx, nx))
        if k:
            A[r, xoff[k] : xoff[k] + nx] = Ak
        else:
            b[r] = -Ak @ x0
        A[r, uoff[k] : uoff[k] + nu] = 0.1 * rng.standard_normal((nx, nu))
        A[r, xoff[k + 1] : xoff[k + 1] + nx] = -np.eye(nx)
    diag = np.zeros(n)
    q = np.zeros(n)
    target = 5.0 * rng.standard_normal(nx)
    for k in range(1, N + 1):
        diag[xoff[k] : xoff[k] + nx] = 1.0
        q[xoff[k] : xoff[k] + nx] = -target
    for k in range(N):
        diag[uoff[k] : uoff[k] + nu] = 0.1
    lb, ub = np.full(n, -np.inf), np.full(n, np.inf)
    for k in range(N):
        lb[uoff[k] : uoff[k] + nu] = -1.0
        ub[uoff[k] : uoff[k] + nu] = 1.0
    return StagedQP(sp.diags(diag, format="csc"), q, A=sp.csc_matrix(A), b=b, lb=lb, ub=ub,
                    stages=st)


@pytest.fixture
def no_guard(monkeypatch):
    """Fail the test if any solve would go to a guard worker (or start its zygote)."""
    from mpc_casadi.qp import guard

    def refuse(*args, **kwargs):
        raise AssertionError("a guard worker was used")

    monkeypatch.setattr(guard, "ProcessGuard", refuse)
    monkeypatch.setattr(guard, "prestart", refuse)


def test_a_tiny_budget_caps_the_iterations_in_process(no_guard):
    """Budget a third of the unbounded solve: TIME_LIMIT from a capped count, in process,
    within the budget; an ample budget gives bit for bit the unbounded answer."""
    _direct_or_skip()
    qp = ocp_qp(120, 6, 3, seed=1)
    free = make_backend("hpipm", qp)
    ref = free.solve()
    assert ref.status is S.SOLVED and ref.info["hpipm_call"] == "direct"
    needed = ref.iterations
    assert needed >= 6
    ample = make_backend("hpipm", qp)
    ample.set_time_limit(0.5)
    assert ample.bound_kind == "time" and ample._guard is None
    sol = ample.solve()
    assert sol.status is S.SOLVED and sol.info["hpipm_iteration_cap"] == 60
    assert np.array_equal(sol.x, ref.x) and sol.iterations == needed
    # the cost model: the worst of the last COST_WINDOW solves (the first, cold one with its
    # page faults flushed out), × COST_SAFETY; a budget in which it allows 3 iterations
    from mpc_casadi.qp.solvers.hpipm_ import COST_SAFETY, COST_WINDOW

    for _ in range(COST_WINDOW):
        free.solve()
    clock = free._map.clock
    from mpc_casadi.qp.backend import native_margin

    native = COST_SAFETY * (max(clock.fixed) + 3.5 * max(clock.per_iteration))
    budget = native
    for _ in range(60):  # the budget whose native limit (budget − its margin) is `native`
        budget = native + native_margin(budget)
    tight = make_backend("hpipm", qp)
    tight.set_time_limit(budget)
    assert tight.native_time_limit == pytest.approx(native, rel=1e-6)
    capped = 0
    for _ in range(5):
        sol = tight.solve()
        cap = sol.info["hpipm_iteration_cap"]
        assert sol.status is S.TIME_LIMIT, (sol.status, cap, needed)
        assert cap <= 3 and sol.iterations <= cap
        capped += cap > 0 and sol.iterations == cap  # HPIPM ran up to the cap, then stopped
        assert not np.isfinite(sol.x).any()  # no answer passed on
        # in process, within the budget (a scheduler delay of the test process aside)
        assert sol.info["call_time"] <= budget + 0.02, (sol.info["call_time"], budget)
    assert capped >= 1  # (a slower iteration measured meanwhile lowers the cap, even to 0)
    # the same backend with an ample limit again: solved, same answer
    tight.set_time_limit(0.5)
    again = tight.solve()
    assert again.status is S.SOLVED and np.array_equal(again.x, ref.x)


def test_no_iteration_left_means_no_call(no_guard):
    from mpc_casadi.qp.solvers.hpipm_ import _IterationClock

    _direct_or_skip()
    clock = _IterationClock()
    assert clock.cap(1e-9, 60) == 60  # nothing measured yet: the settings' cap
    clock.record(call=1e-3, ipm=0.8e-3, iterations=8)  # 0.1 ms per iteration, 0.2 ms rest
    assert clock.cap(1.0, 60) == 60
    assert clock.cap(1.45e-3, 60) == 5  # (s − 2·0.2 ms) / (2·0.1 ms) = 5.25
    assert clock.cap(0.3e-3, 60) == 0
    assert clock.cap(float("nan"), 60) == 0 and clock.cap(float("inf"), 60) == 60
    flat = _IterationClock()
    flat.record(call=1e-3, ipm=0.0, iterations=0)  # solves without iterations (no bounds)
    assert flat.measured and flat.cap(3e-3, 60) == 60 and flat.cap(1e-3, 60) == 0
    qp = ocp_qp(30, 4, 2, seed=2)
    be = make_backend("hpipm", qp)
    be.set_time_limit(1e-6)  # calibrates once; then not one iteration fits
    sol = be.solve()
    assert sol.status is S.TIME_LIMIT and sol.info["hpipm_iteration_cap"] == 0
    assert sol.iterations == 0 and be._guard is None


def test_structured_nmpc_is_bounded_in_process_with_unchanged_results(no_guard):
    """The default budget no longer sends the structured NMPC's HPIPM to a guard worker;
    the closed loop is the one without a budget, input for input."""
    from mpc_casadi.delphin2 import ONBOARD_LIMITS, delphin2_model
    from mpc_casadi.nmpc import NMPCController, NMPCSettings
    from mpc_casadi.shell.fallback import FallbackSettings
    from mpc_casadi.sim import Simulator

    _direct_or_skip()
    model = delphin2_model()
    s = NMPCSettings(Np=20, dt=0.1, Nc=5, formulation="structured", output_weight=1.0,
                     du_weight=1.25)
    x0 = np.array([0.0, 0.0, 0.0, 0.0, 0.7, 0.7])
    ctrls = [NMPCController(model, s, ONBOARD_LIMITS, x0=x0, estimator="input",
                            fallback=FallbackSettings(solve_time_periods=p))
             for p in (5.0, 0.0)]
    sim = Simulator(model, 0.1, x0=x0)
    y, r = sim.measure(), np.array([1.0, 0.0])
    for _ in range(8):
        u = [c.make_step(y, r) for c in ctrls]
        assert np.array_equal(u[0], u[1])
        y = sim.make_step(u[0])
    bounded = ctrls[0]
    assert bounded._bounded is not None and bounded._bounded._guard is None
    assert bounded._bounded.time_limit == pytest.approx(0.5)
    assert all(rec.status is S.SOLVED and rec.source == "qp" for rec in bounded.log)


def test_plugin_path_stays_guarded():
    """CasADi's plugin has no limit and no iteration hook per call: its solves run in the
    guard worker under a limit."""
    from mpc_casadi.qp.solvers.hpipm_ import HpipmSettings

    qp = ocp_qp(10, 3, 1, seed=3)
    be = make_backend("hpipm", qp, HpipmSettings(direct=False))
    be.set_time_limit(5.0)
    try:
        assert be.bound_kind == "process" and be._guard is not None
        sol = be.solve()
        assert sol.status is S.SOLVED
        ref = make_backend("hpipm", qp).solve()
        np.testing.assert_allclose(sol.x, ref.x, atol=1e-8)
    finally:
        be.set_time_limit(None)
