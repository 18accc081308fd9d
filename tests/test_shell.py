"""The controller shell's parts, and the NMPC honouring every FallbackSettings field."""

from __future__ import annotations

import numpy as np
import pytest

import mpc_casadi as mc
from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc
from mpc_casadi.shell.gate import GATE_PASS, GATE_REACQUIRE, GATE_REJECT, InnovationGate
from mpc_casadi.shell.ladder import FallbackLadder
from mpc_casadi.shell.screening import SignalScreen
from mpc_casadi.shell.stuck import StuckSensorDetector

R = np.array([1.0, 0.0])


def test_signal_screen():
    s = SignalScreen("y", 2, np.array([-1.0, -2.0]), np.array([1.0, 2.0]), raise_invalid=False)
    y, ok = s.check(np.array([0.5, 1.5]))
    assert ok and y.tolist() == [0.5, 1.5]
    assert s.check([0.5, 2.5]) == (None, False)
    assert s.check([np.nan, 0.0]) == (None, False)
    with pytest.raises(mc.DimensionError, match="length 2"):
        s.check([1.0, 2.0, 3.0])
    strict = SignalScreen("r", 2, s.lo, s.hi, raise_invalid=True)
    with pytest.raises(mc.ValidationError, match="implausible"):
        strict.check([0.0, 5.0])
    with pytest.raises(mc.ValidationError, match="NaN"):
        strict.check([0.0, np.inf])


def test_gate_initial_reject_reacquire():
    g = InnovationGate(np.array([0.5]), reacquire_after=3, init_samples=2)
    assert not g.initial(np.array([0.0])) and g.initial(np.array([0.1]))
    pred = np.array([0.0])
    assert g.check(np.array([0.2]), lambda: pred) == GATE_PASS
    assert g.check(np.array([2.0]), lambda: pred) == GATE_REJECT
    assert g.check(np.array([2.1]), lambda: pred) == GATE_REJECT
    assert g.check(np.array([2.2]), lambda: pred) == GATE_REACQUIRE
    assert InnovationGate(None, 3, 1).check(np.array([1e9]), lambda: pred) == GATE_PASS


@pytest.mark.parametrize("absolute", [False, True])
def test_ladder_shifts_then_holds(absolute):
    lad = FallbackLadder(1, absolute)
    u_prev = np.array([1.0])
    moves = np.array([[0.5], [0.25], [0.125]])
    du, src = lad.step(moves, u_prev)
    assert src == "qp" and du[0] == (0.5 - 1.0 if absolute else 0.5)
    du, src = lad.step(None, u_prev)
    assert src == "shifted_plan" and du[0] == (0.25 - 1.0 if absolute else 0.25)
    assert lad.step(None, u_prev)[1] == "shifted_plan"
    du, src = lad.step(None, u_prev)
    assert src == "hold" and du[0] == 0.0


def test_stuck_detector():
    det = StuckSensorDetector(2, after=4, u_max=np.array([10.0]))
    y = np.array([1.0, 2.0])
    flags = []
    for k in range(6):
        flags.append(det.update(y.copy() + np.array([0.0, k])))  # output 0 frozen
        det.input_moved(np.array([0.1]), np.array([5.0]))
    assert flags == [False, False, False, True, True, True]
    det.reset()
    for _ in range(6):  # frozen but the input neither moves nor pushes: not flagged
        assert not det.update(y.copy())
        det.input_moved(np.array([0.0]), np.array([5.0]))
    for _ in range(4):  # the input pushes at its upper limit (full thrust)
        flag = det.update(y.copy())
        det.input_moved(np.array([0.0]), np.array([10.0]))
    assert flag


@pytest.mark.parametrize("bad", [0, 1, -1, 2.5])
def test_stuck_after_is_validated(bad):
    if bad == 0:
        assert mc.FallbackSettings(stuck_after=0).stuck_after == 0
        return
    with pytest.raises(mc.ValidationError, match="stuck_after"):
        mc.FallbackSettings(stuck_after=bad)


def test_half_a_range_is_refused():
    with pytest.raises(mc.ValidationError, match="both"):
        mc.FallbackSettings(output_min=-1.0)


# -- the NMPC honours the fallback settings as the linear controller does ----------------------
def test_nmpc_init_samples_waits_for_agreeing_readings():
    fb = mc.FallbackSettings(init_samples=3, max_innovation=0.5)
    ctrl = delphin2_nmpc(NMPC_FIG2, fallback=fb)
    sources = []
    for y in ([8.0, 0.0], [0.0, 0.0], [0.01, 0.0], [0.0, 0.0], [0.0, 0.0]):
        ctrl.make_step(np.array(y), R)
        sources.append(ctrl.log[-1].source)
    assert sources[:3] == ["hold", "hold", "hold"] and sources[-1] == "qp"
    assert abs(ctrl.x_hat[0]) < 0.1  # the glitch did not become the estimate


def test_nmpc_on_invalid_input_raise_and_setpoint_clip():
    fb = mc.FallbackSettings(on_invalid_input="raise", setpoint_min=[0.0, -0.1],
                             setpoint_max=[0.5, 0.1])
    ctrl = delphin2_nmpc(NMPC_FIG2, fallback=fb)
    with pytest.raises(mc.ValidationError, match="implausible"):
        ctrl.make_step(np.array([1e6, 0.0]), R)
    with pytest.raises(mc.ValidationError, match="NaN"):
        ctrl.make_step(np.array([0.0, 0.0]), np.array([np.nan, 0.0]))
    for _ in range(150):
        ctrl.make_step(np.array([ctrl.x_hat[0], 0.0]), np.array([3.0, 0.0]))
    assert ctrl.x_hat[0] < 0.6  # the demand was clipped to 0.5 m
    with pytest.raises(mc.ValidationError, match="measured disturbance"):
        ctrl.make_step(np.array([0.0, 0.0]), R, d=[1.0])


def test_nmpc_explicit_ranges_are_used():
    fb = mc.FallbackSettings(output_min=[-1.0, -1.0], output_max=[3.0, 1.0],
                             setpoint_valid_min=[0.0, -0.5], setpoint_valid_max=[2.0, 0.5])
    ctrl = delphin2_nmpc(NMPC_FIG2, fallback=fb)
    ctrl.make_step(np.array([3.5, 0.0]), R)
    assert not ctrl.log[-1].measurement_ok
    ctrl.make_step(np.array([0.0, 0.0]), np.array([2.5, 0.0]))
    assert not ctrl.log[-1].setpoint_ok
    assert ctrl.counters.invalid_measurement == 1 and ctrl.counters.invalid_setpoint == 1


def test_nmpc_refuses_partial_measurements():
    with pytest.raises(mc.ValidationError, match="partial_measurements"):
        delphin2_nmpc(NMPC_FIG2, fallback=mc.FallbackSettings(partial_measurements=True))
