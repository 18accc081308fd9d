"""The compiled NMPC run time: the Python controller's log, counters, reset and typed errors."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from mpc_casadi.codegen import CompiledNMPC, compile_controller
from mpc_casadi.core.errors import (
    CodegenError,
    ConcurrentUseError,
    DimensionError,
    ValidationError,
)
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS, tank_simulator
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.qp.solvers.daqp_ import DaqpSettings
from mpc_casadi.shell.fallback import FallbackSettings

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")

X0, U0 = [0, 0, 0, 0, 0.7, 0.7], [0.7, 0.7]


def _nmpc(iter_limit: int = 1000, **fb) -> NMPCController:
    s = NMPCSettings(Np=20, dt=0.1, Nc=4, output_weight=[20.0, 50.0], solver="rti")
    fallback = FallbackSettings(max_innovation=np.inf, **fb)
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend="daqp", x0=X0, u0=U0,
                          fallback=fallback, record=True,
                          backend_settings=DaqpSettings(iter_limit=iter_limit))


def _inputs(steps: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Measurements of a noisy simulator under a fixed input, with faults, and set-points."""
    sim = tank_simulator()
    out = []
    for k in range(steps):
        y = sim.make_step(np.array([3.0, 3.5]))
        r = np.array([1.0, 0.0])
        if k in (7, 8, 30):
            y = np.array([np.nan, 0.0])
        if 15 <= k < 24:
            y = out[14][0].copy()  # a stuck sensor while the inputs move
        if k in (11, 12):
            r = np.array([np.inf, 0.0])
        out.append((np.array(y, dtype=float), r))
    return out


@pytest.fixture(scope="module")
def compiled():
    cc = compile_controller(_nmpc(), opt="-O0")  # one API: dispatched to compile_nmpc
    return cc


def test_compile_controller_dispatches_an_nmpc(compiled):
    assert isinstance(compiled, CompiledNMPC)
    assert compiled.record and compiled.log == []


@pytest.mark.parametrize("iter_limit", [1000, 3])
def test_log_and_counters_match_the_python_controller(compiled, iter_limit):
    """Faults (NaN y, inf r, a stuck sensor); iter_limit=3: MAX_ITER steps, shifted plans."""
    py = _nmpc(iter_limit)
    cc = compiled if iter_limit == 1000 else compile_controller(_nmpc(iter_limit), opt="-O0")
    cc.reset()
    for y, r in _inputs(40):
        up, uc = py.make_step(y, r), cc.make_step(y, r)
        assert np.max(np.abs(up - uc)) <= 1e-9
    pc, ccn = py.counters, cc.counters
    for name in ("qp", "shifted_plan", "hold", "invalid_measurement", "invalid_setpoint",
                 "stuck_sensor", "reacquired", "partial_measurement"):
        assert getattr(ccn, name) == getattr(pc, name), name
    assert ccn.invalid_measurement == 3 and ccn.invalid_setpoint == 2
    if iter_limit == 3:  # the ladder was exercised, in C as in Python
        assert ccn.shifted_plan > 0 and ccn.hold > 0 and ccn.statuses.get("max_iter", 0) > 0
    else:  # the inputs moved while the sensor was stuck
        assert ccn.qp == 40 and ccn.stuck_sensor > 0
    assert ccn.statuses == pc.statuses
    assert len(cc.log) == len(py.log) == 40
    for a, b in zip(py.log, cc.log, strict=True):
        assert (a.status, a.source) == (b.status, b.source)
        assert (a.measurement_ok, a.setpoint_ok, a.stuck_sensor) == (
            b.measurement_ok, b.setpoint_ok, b.stuck_sensor)
        assert a.iterations == b.iterations and a.sqp_iterations == b.sqp_iterations
        for f in ("u", "du_applied", "du_solver", "x_hat", "d_hat"):
            assert np.max(np.abs(getattr(a, f) - getattr(b, f))) <= 1e-9, f
        assert b.solve_time > 0 and b.step_time >= b.solve_time
        assert np.isnan(b.prep_time)
        assert b.budget_overrun == (b.status is SolverStatus.MAX_ITER)
        if b.status is SolverStatus.SOLVED:
            assert 0.0 <= b.primal_residual <= 1e-6


def test_reset_replays_bit_for_bit(compiled):
    cc = compiled
    cc.reset()
    seq = _inputs(25)
    first = np.array([cc.make_step(y, r) for y, r in seq])
    n = cc.counters.qp
    cc.reset()
    assert cc.log == [] and cc.counters.qp == 0 and np.array_equal(cc.u, cc.initial_input)
    again = np.array([cc.make_step(y, r) for y, r in seq])
    assert np.array_equal(first, again) and cc.counters.qp == n
    with pytest.raises(CodegenError, match="resets to the state it was compiled from"):
        cc.reset(u0=[1.0, 1.0])


@pytest.mark.parametrize("y, r, error", [
    (np.array([0.1 + 1j, 0.0]), np.array([1.0, 0.0]), ValidationError),
    (np.zeros(3), np.array([1.0, 0.0]), DimensionError),
    (np.zeros(2), np.zeros((2, 2)), DimensionError),
    ("0.1 0.2", np.array([1.0, 0.0]), ValidationError),
    (np.zeros(2), [object(), 1.0], ValidationError),
    (None, np.array([1.0, 0.0]), DimensionError),
])
def test_bad_input_raises_typed_errors_and_changes_nothing(compiled, y, r, error):
    cc = compiled
    cc.reset()
    cc.make_step(np.zeros(2), np.array([1.0, 0.0]))
    z_before, u_before = cc.state()[0], cc.u
    with pytest.raises(error):
        cc.make_step(y, r)
    assert np.array_equal(cc.state()[0], z_before) and np.array_equal(cc.u, u_before)
    assert len(cc.log) == 1 and cc.counters.qp + cc.counters.hold == 1


def test_raise_on_invalid_input_and_thread_guard():
    cc = compile_controller(_nmpc(on_invalid_input="raise"), opt="-O0", record=False)
    with pytest.raises(ValidationError, match="NaN or infinite"):
        cc.make_step(np.array([np.nan, 0.0]), np.array([1.0, 0.0]))
    assert cc.counters.invalid_measurement == 0 and cc.log == []
    cc._lock.acquire()
    try:
        with pytest.raises(ConcurrentUseError):
            cc.make_step(np.zeros(2), np.array([1.0, 0.0]))
    finally:
        cc._lock.release()
    u = cc.make_step(np.zeros(2), np.array([1.0, 0.0]))
    assert np.all(np.isfinite(u)) and cc.counters.qp == 1 and cc.log == []


def test_wild_measurements_give_the_python_statuses(compiled):
    """y and r drawn in ±1 every step: from step 4 the RK4 prediction of the estimate is not
    finite while the model is defined there, so both EKFs hold the estimate (P + Q), and every
    guess from it fails to linearise but the last finite linearisation point (the fifth guess
    candidate, the anchor, with the estimate as δz0): measured 296 re-seeds, every step solved.

    (Before the EKF hold rule and the anchor candidate, Python reverted the estimate and this
    run had a DAQP NONCONVEX step and shifted plans; Python now solves all 300 steps of seeds
    1-24, so that case is no longer reached by this input.)
    """
    py, cc = _nmpc(), compiled
    cc.reset()
    rng = np.random.default_rng(1)
    for _ in range(300):
        y, r = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
        assert np.max(np.abs(py.make_step(y, r) - cc.make_step(y, r))) <= 1e-9
        assert np.max(np.abs(cc.state()[0] - py.estimator.z_hat)) <= 1e-9
    assert cc.counters == py.counters
    assert [b.status for b in cc.log] == [a.status for a in py.log]
    # the hold rule and the anchor candidate were exercised, in C as in Python
    assert py.estimator.rejected_updates >= 250 and cc.last_info["reseeds"] == py.reseeds >= 250


def test_daqp_nonconvex_is_recorded_as_numerical_error():
    """DAQP's NONCONVEX (-5) is NUMERICAL_ERROR for both backends' maps (QPBackend.solve's rule
    when the toolkit's own convexity check passed); no set-point: INVALID_INPUT."""
    from mpc_casadi.codegen.nmpc_runtime import qp_status

    for native in (True, False):
        assert qp_status(True, -5, native) is SolverStatus.NUMERICAL_ERROR
        assert qp_status(True, 1, native) is SolverStatus.SOLVED
        assert qp_status(False, 1, native) is SolverStatus.INVALID_INPUT
    assert qp_status(True, 0, True) is SolverStatus.NUMERICAL_ERROR  # no solve: failed build
