import numpy as np
import pytest

from mpc_casadi import ValidationError
from mpc_casadi.sim.metrics import step_metrics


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


def _first_order(duration: float, tau: float = 1.0, dt: float = 0.1):
    t = np.arange(0, duration + dt / 2, dt)
    return t, 1.0 - np.exp(-t / tau)


def test_short_run_that_settled_is_stable():
    t, y = _first_order(10.0)  # enters the 10 % band at 2.3 s, 7.7 s before the end
    m = step_metrics(t, y, 0.0, 1.0)
    assert m.stable and m.settling_time == pytest.approx(2.4)
    assert not step_metrics(t, y, 0.0, 1.0, stable_window=10.0).stable  # explicit window
    assert step_metrics(t, y, 0.0, 1.0, stable_window=0.0).stable


def test_short_run_that_settles_at_the_very_end_is_not():
    t, y = _first_order(10.0, tau=4.0)  # enters the band at 9.3 s: 0.7 s < 2.5 s window
    m = step_metrics(t, y, 0.0, 1.0)
    assert not m.stable and np.isnan(m.settling_time)
    assert step_metrics(t, y, 0.0, 1.0, stable_window=0.5).stable


def test_short_oscillation_is_still_unstable():
    t = np.arange(0, 10, 0.1)
    m = step_metrics(t, 1.0 - 0.5 * np.cos(3.0 * t), 0.0, 1.0)
    assert not m.stable


@pytest.mark.parametrize("duration", [40.0, 60.0])
def test_window_is_ten_seconds_for_the_paper_runs(duration):
    # the study's runs last 40 s (quick) or 60 s: a run entering the band 9 s before the end
    # is unsettled as with the 10 s window, one entering 11 s before the end settled
    t = np.arange(0, duration + 0.05, 0.1)
    for before_end, stable in ((9.0, False), (11.0, True)):
        y = np.where(t < duration - before_end, 0.0, 1.0)
        assert step_metrics(t, y, 0.0, 1.0).stable is stable
        assert step_metrics(t, y, 0.0, 1.0, stable_window=10.0).stable is stable


def test_bad_window_and_text_are_typed_errors():
    t, y = _first_order(10.0)
    with pytest.raises(ValidationError, match="stable_window"):
        step_metrics(t, y, 0.0, 1.0, stable_window=-1.0)
    with pytest.raises(ValidationError, match="y must be numeric"):
        step_metrics(t, ["0.5"] * t.size, 0.0, 1.0)
