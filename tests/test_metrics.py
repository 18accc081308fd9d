import numpy as np
import pytest

from mpc_casadi import ValidationError
from mpc_casadi.metrics import step_metrics


def test_metrics_on_a_hand_made_response():
    t = np.arange(0, 60, 0.1)
    y = np.clip(t / 10, 0, 1.0)  # ramp to 1 m in 10 s
    y = np.where((t > 10) & (t < 12), 1.05, y)  # 5 % overshoot
    m = step_metrics(t, y, 0.0, 1.0)
    assert m.overshoot_pct == pytest.approx(5.0)
    assert m.settling_time == pytest.approx(9.0)  # first sample at ≥ 0.9 m
    assert m.stable and m.final_value == pytest.approx(1.0)


def test_oscillation_is_unstable_and_never_settles():
    t = np.arange(0, 60, 0.1)
    y = 1.0 - 0.5 * np.cos(0.5 * t)
    m = step_metrics(t, y, 0.0, 1.0)
    assert not m.stable
    assert np.isnan(m.settling_time)
    assert m.overshoot_pct == pytest.approx(50.0, abs=0.1)


def test_settling_counts_the_last_entry_into_the_band():
    t = np.arange(0, 30, 1.0)
    y = np.ones_like(t)
    y[:5] = 0.0
    y[12] = 1.2  # leaves the band once at t=12
    m = step_metrics(t, y, 0.0, 1.0)
    assert m.settling_time == pytest.approx(13.0)
    assert m.overshoot_pct == pytest.approx(20.0)


def test_metrics_reject_bad_input():
    with pytest.raises(ValidationError):
        step_metrics(np.arange(3), np.arange(4), 0, 1)
    with pytest.raises(ValidationError):
        step_metrics(np.arange(3.0), np.arange(3.0), 1.0, 1.0)
