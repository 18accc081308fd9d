"""Closed-loop robustness of the onboard Delphin2 MPC on the nonlinear plant (fast subset).

Each run: surface → 1 m step at t = 0, 100 s at 10 Hz on the 6-state nonlinear plant with
thruster lag and noisy sensors; a fault from the start or at t = 40 s. Checked: no input ever
outside its amplitude/rate limits, no dive (max depth), pitch bounded, and the integral action
removes the offset (mean depth error over the last 10 s). The full table is
``experiments/robustness_scenarios/run.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from mpc_casadi.delphin2 import Delphin2Parameters, delphin2_model, hover_trim
from mpc_casadi.delphin2.presets import ONBOARD, delphin2_controller, tank_simulator
from mpc_casadi.sim.closed_loop import run_closed_loop
from mpc_casadi.sim.metrics import step_metrics

P0 = Delphin2Parameters()
DT = 0.1
STEPS = 1000
K_EVENT = 400
T_EVENT = K_EVENT * DT


def window(k0: int, n: int, change):
    def filt(k, y):
        return change(y.copy()) if k0 <= k < k0 + n else y

    return filt


def spike(amount: float):
    def change(y):
        y[0] += amount
        return y

    return change


def nan(y):
    return np.full_like(y, np.nan)


def run(params=P0, event_params=None, filt=None, steps=STEPS):
    ctrl = delphin2_controller(ONBOARD)
    sim = tank_simulator(params, seed=1)
    events = []
    if event_params is not None:
        model = delphin2_model(event_params, thruster_lag=True)
        events = [(T_EVENT, lambda s: s.replace_model(model))]
    res = run_closed_loop(ctrl, sim, [1.0, 0.0], steps, events=events, measurement_filter=filt)
    return ctrl, res


SCENARIOS = {
    "nominal": {},
    "buoyancy_lost_50": {"event_params": P0.with_changes(B=0.5 * P0.B)},
    "buoyancy_gained_50": {"event_params": P0.with_changes(B=1.5 * P0.B)},
    "mass_plus_20": {"params": P0.with_changes(M=1.2 * P0.M)},
    "mass_minus_20": {"params": P0.with_changes(M=0.8 * P0.M)},
    "thruster_lag_x2": {"params": P0.with_changes(T_T=2 * P0.T_T)},
    "dropout_1s": {"filt": window(K_EVENT, 10, nan)},
    "spike_down_2m": {"filt": window(K_EVENT, 1, spike(2.0))},
    "spike_up_2m": {"filt": window(K_EVENT, 1, spike(-2.0))},
}


@pytest.fixture(scope="module", params=sorted(SCENARIOS))
def scenario(request):
    ctrl, res = run(**SCENARIOS[request.param])
    return request.param, ctrl, res


def test_limits_never_violated(scenario):
    _, ctrl, res = scenario
    assert res.limit_violations() == 0
    lim = ctrl.constraints
    assert np.all(res.u >= lim.u_min - 1e-12) and np.all(res.u <= lim.u_max + 1e-12)
    assert np.all(np.abs(res.du) <= lim.du_max + 1e-12)


def test_no_dive_and_pitch_bounded(scenario):
    _, _, res = scenario
    assert np.max(res.y_true[:, 0]) < 1.3  # a 1 m demand never takes the vehicle below 1.3 m
    assert np.rad2deg(np.max(np.abs(res.y_true[:, 1]))) < 10.0


def test_integral_action_removes_the_offset(scenario):
    _, _, res = scenario
    err = res.y_true[:, 0] - 1.0
    assert abs(np.mean(err[-100:])) < 0.02  # mean over the last 10 s
    assert np.max(np.abs(err[-100:])) < 0.08


def test_every_step_came_from_the_qp_and_dropouts_are_counted(scenario):
    name, ctrl, res = scenario
    assert res.sources.count("qp") == STEPS
    # a 1 s dropout is 10 NaN samples; a single 2 m spike is beyond the onboard 0.5 m gate
    expected = {"dropout_1s": 10, "spike_up_2m": 1, "spike_down_2m": 1}
    assert ctrl.counters.invalid_measurement == expected.get(name, 0)


def test_buoyancy_loss_is_a_real_disturbance_that_the_controller_rejects():
    """Guard against a scenario that does nothing: without the event there is no excursion."""
    _, res_nom = run(steps=700)
    _, res_lost = run(event_params=P0.with_changes(B=0.5 * P0.B), steps=700)
    dev_nom = np.max(np.abs(res_nom.y_true[K_EVENT:, 0] - 1.0))
    dev_lost = np.max(res_lost.y_true[K_EVENT:, 0] - 1.0)
    assert dev_lost > 0.08 > dev_nom  # the vehicle sinks first (less lift) ...
    assert abs(np.mean(res_lost.y_true[-100:, 0] - 1.0)) < 0.02  # ... then is brought back
    # and the thrust settles lower, near the new hover trim (total = new net buoyancy)
    total = np.mean(res_lost.u[-100:].sum(axis=1))
    assert total == pytest.approx(-0.5 * P0.B, abs=0.4)


def test_nominal_step_matches_the_onboard_behaviour():
    _, res = run(steps=400)
    m = step_metrics(res.t, res.y_true[:, 0], 0.0, 1.0)
    assert m.overshoot_pct < 20.0
    assert m.settling_time < 25.0


@pytest.mark.parametrize("glitch", [-1e4, -1e12, 1e4])
def test_one_gross_depth_glitch_does_not_drive_the_vehicle_down(glitch):
    ctrl, res = run(filt=window(K_EVENT, 1, spike(glitch)), steps=600)
    assert np.max(res.y_true[:, 0]) < 1.3
    assert ctrl.counters.invalid_measurement == 1  # the glitch was gated, nothing else


def test_one_absurd_depth_sample_does_not_drive_the_vehicle_down():
    ctrl, res = run(filt=window(K_EVENT, 1, spike(-100.0)), steps=600)
    assert np.max(res.y_true[:, 0]) < 1.3
    assert ctrl.counters.invalid_measurement == 1


def test_restart_deeper_than_the_gate_takes_control():
    _, u_trim = hover_trim(P0, thruster_lag=True)
    ctrl = delphin2_controller(ONBOARD, u0=u_trim)
    sim = tank_simulator(P0.with_changes(B=0.8 * P0.B), seed=1, u0=u_trim)  # slightly heavy
    sim.reset(np.r_[6.0, 0.0, 0.0, 0.0, u_trim])
    res = run_closed_loop(ctrl, sim, [6.0, 0.0], 300)
    assert res.sources[-1] == "qp"
    assert abs(res.y_true[-1, 0] - 6.0) < 0.2


def test_restart_with_initial_dropout_does_not_dive():
    _, u_trim = hover_trim(P0, thruster_lag=True)
    ctrl = delphin2_controller(ONBOARD, u0=u_trim)
    sim = tank_simulator(P0, seed=1, u0=u_trim)
    sim.reset(np.r_[2.0, 0.0, 0.0, 0.0, u_trim])
    res = run_closed_loop(ctrl, sim, [2.0, 0.0], 300, measurement_filter=window(0, 10, nan))
    assert np.max(res.y_true[:, 0]) < 2.05
