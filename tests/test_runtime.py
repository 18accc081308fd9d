"""MPCController.compile(): the generated C step behind make_step equals the Python step."""

import shutil
from dataclasses import replace

import numpy as np
import pytest

from mpc_casadi.codegen.runtime import CompiledRuntime, compile_controller
from mpc_casadi.core.errors import CodegenError, DimensionError, ValidationError
from mpc_casadi.delphin2.c_trace import record
from mpc_casadi.delphin2.presets import PAPER_FIG2, delphin2_controller
from mpc_casadi.delphin2.scenarios import AGGRESSIVE
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(scope="module")
def constrained():
    """The all-move-constrained Delphin2 controller on the stress trace, and its compiled twin."""
    ctrl = delphin2_controller(AGGRESSIVE)
    trace = record(ctrl, 300, "stress")
    return ctrl, list(ctrl.log), ctrl.counters, trace, compile_controller(ctrl)


def test_closed_loop_equals_python(constrained):
    _, py_log, py_counters, trace, rt = constrained
    assert isinstance(rt, CompiledRuntime)
    rt.reset()
    u = np.array([rt.make_step(y, r) for y, r in zip(trace.y, trace.r, strict=True)])
    np.testing.assert_allclose(u, trace.u, atol=1e-12, rtol=0)
    assert rt.counters == py_counters
    assert len(rt.log) == len(py_log) == 300
    for a, b in zip(rt.log, py_log, strict=True):
        assert (a.status, a.source, a.iterations) == (b.status, b.source, b.iterations)
        assert (a.measurement_ok, a.setpoint_ok, a.budget_overrun) == (
            b.measurement_ok, b.setpoint_ok, b.budget_overrun
        )
        for f in ("u", "du_applied", "du_solver", "x_hat"):
            np.testing.assert_allclose(getattr(a, f), getattr(b, f), atol=1e-12, rtol=0)
        if np.isnan(b.primal_residual):
            assert np.isnan(a.primal_residual)
        else:
            assert a.primal_residual == pytest.approx(b.primal_residual, abs=1e-12)
    # the trace must exercise constraints, iteration caps and invalid inputs
    assert py_counters.invalid_measurement > 0 and py_counters.invalid_setpoint > 0
    assert sum(r.iterations > 1 for r in py_log) > 50
    assert any(r.budget_overrun for r in py_log)


def test_reset_and_signal_checks(constrained):
    _, _, _, trace, rt = constrained
    rt.reset()
    first = rt.make_step(trace.y[0], trace.r[0])
    rt.make_step(trace.y[1], trace.r[1])
    rt.reset()
    np.testing.assert_array_equal(rt.make_step(trace.y[0], trace.r[0]), first)
    assert len(rt.log) == 1 and rt.counters.qp + rt.counters.hold == 1
    with pytest.raises(DimensionError, match="length 2"):
        rt.make_step([1.0, 2.0, 3.0], [0.0, 0.0])
    with pytest.raises(CodegenError, match="reset"):
        rt.reset(u0=[1.0, 1.0])


class _BadFloat:
    def __float__(self):
        raise ArithmeticError("no value")


def test_complex_and_unconvertible_input_raise_validation_errors(constrained):
    # issue 18: a complex ndarray of the right shape escaped as a plain TypeError (np.copyto)
    _, _, _, trace, rt = constrained
    rt.reset()
    with pytest.raises(ValidationError, match="complex"):
        rt.make_step(np.array([1.0 + 1j, 0.0]), trace.r[0])
    with pytest.raises(ValidationError, match="complex"):
        rt.make_step(trace.y[0], [1j, 0.0])
    with pytest.raises(ValidationError, match="ArithmeticError"):
        rt.make_step([_BadFloat(), 0.0], trace.r[0])
    with pytest.raises(ValidationError, match="ArithmeticError"):
        rt.compiled.make_step([_BadFloat(), 0.0], trace.r[0])
    assert len(rt.log) == 0  # nothing was stepped
    np.testing.assert_allclose(rt.make_step(trace.y[0], trace.r[0]), trace.u[0], atol=1e-12)


def test_unsupported_features_raise_typed_errors():
    with pytest.raises(CodegenError, match="backend='hildreth'"):
        compile_controller(delphin2_controller(replace(PAPER_FIG2, backend="osqp")))
    with pytest.raises(CodegenError, match="time_limit"):
        budgeted = HildrethSettings(time_limit=0.01)
        compile_controller(delphin2_controller(PAPER_FIG2, backend_settings=budgeted))
    ctrl = delphin2_controller(PAPER_FIG2)
    sparse = MPCController(ctrl.plant, replace(ctrl.settings, formulation="sparse"),
                           ctrl.constraints)
    with pytest.raises(CodegenError, match="condensed"):
        compile_controller(sparse)


@pytest.mark.parametrize(
    "settings", [HildrethSettings.fast(), HildrethSettings(finish=True, finish_after=3, omega=1.3)],
    ids=["fast", "finish+omega"],
)
def test_finishing_step_in_c_equals_python(settings):
    ctrl = delphin2_controller(AGGRESSIVE, backend_settings=settings, fallback=FallbackSettings())
    trace = record(ctrl, 200, "stress")
    py_log = list(ctrl.log)
    rt = compile_controller(ctrl, record=True)
    u = np.array([rt.make_step(y, r) for y, r in zip(trace.y, trace.r, strict=True)])
    np.testing.assert_allclose(u, trace.u, atol=1e-12, rtol=0)
    assert [r.status for r in rt.log] == [r.status for r in py_log]
    finished = [r for r in py_log if r.iterations > 0]
    assert len(finished) > 50
    # the C step's K comes from C loops, the Python one's from LAPACK/BLAS: when the finishing
    # attempt fires may differ by a sweep on a few steps, the answer (exact) does not
    same = sum(a.iterations == b.iterations for a, b in zip(rt.log, py_log, strict=True))
    assert same >= 0.95 * len(py_log)


def test_invalid_input_raise_policy():
    ctrl = delphin2_controller(
        PAPER_FIG2, fallback=FallbackSettings(on_invalid_input="raise")
    )
    rt = compile_controller(ctrl, record=False)
    rt.make_step([0.0, 0.0], [1.0, 0.0])
    with pytest.raises(ValidationError, match="NaN"):
        rt.make_step([np.nan, 0.0], [1.0, 0.0])
    assert rt.log == [] and rt.counters.qp + rt.counters.hold == 1


def test_plausibility_ranges_in_c_equal_python():
    """A finite reading or set-point outside FallbackSettings' ranges is treated like NaN."""
    # the gate of earlier releases (1e3) set explicitly: the derived default gate would also
    # reject the jumps to the range ends (this test is about the ranges)
    fb = FallbackSettings(output_min=[-1.0, -0.5], output_max=[5.0, 0.5],
                          setpoint_valid_min=[-0.5, -0.3], setpoint_valid_max=[4.0, 0.3],
                          max_innovation=1e3)
    ctrl = delphin2_controller(PAPER_FIG2, fallback=fb)
    rt = compile_controller(ctrl)
    samples = [([0.0, 0.0], [1.0, 0.0]), ([6.0, 0.0], [1.0, 0.0]), ([0.1, -0.6], [1.0, 0.0]),
               ([0.2, 0.0], [4.5, 0.0]), ([0.2, 0.01], [1.0, -0.31]), ([5.0, 0.5], [4.0, 0.3]),
               ([-1.0, -0.5], [-0.5, -0.3]), ([-1.01, 0.0], [1.0, 0.0]), ([0.3, 0.0], [2.0, 0.1])]
    for y, r in samples:
        np.testing.assert_allclose(rt.make_step(y, r), ctrl.make_step(y, r), atol=1e-12, rtol=0)
    assert rt.counters == ctrl.counters
    assert ctrl.counters.invalid_measurement == 3 and ctrl.counters.invalid_setpoint == 2
    assert [a.measurement_ok for a in rt.log] == [b.measurement_ok for b in ctrl.log]
    raising = delphin2_controller(PAPER_FIG2, fallback=replace(fb, on_invalid_input="raise"))
    rt = compile_controller(raising, record=False)
    rt.make_step([0.0, 0.0], [1.0, 0.0])
    with pytest.raises(ValidationError, match="plausibility"):
        rt.make_step([6.0, 0.0], [1.0, 0.0])
    with pytest.raises(ValidationError, match="plausibility"):
        rt.make_step([0.0, 0.0], [4.5, 0.0])


def test_codegen_refuses_the_legacy_verify_rule():
    from mpc_casadi.qp.backend import VerifySettings

    ctrl = delphin2_controller(PAPER_FIG2)
    ctrl.backend.verify = VerifySettings(rule="residuals")
    with pytest.raises(CodegenError, match="rule='residuals'"):
        compile_controller(ctrl)
