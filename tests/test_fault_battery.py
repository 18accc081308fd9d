"""The fault battery and the controller-side reliability regressions (shell, EKF, NLP, threads)."""

from __future__ import annotations

import threading
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest

import mpc_casadi as mc
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.delphin2.fault_battery import (
    FAULTS,
    SHORT_FAULTS,
    Fault,
    build_controller,
    run_battery,
    run_episode,
)
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.shell.defaults import LEGACY_GATE, LEGACY_RANGE


def _check_goals(results) -> None:
    for r in results:
        label = f"{r.fault} / {r.controller} / {r.settings}"
        assert r.recovered, label
        assert r.untyped_errors == 0 and r.typed_errors == 0, label
        assert r.input_violations == 0, label
        if r.settings == "onboard":
            assert r.faulty_used == 0, label


def test_fault_battery_short():
    """Short form: absurd words, a 10 m jump, a 100 rad pitch burst, a stuck sensor, 1e10."""
    _check_goals(run_battery(SHORT_FAULTS))


@pytest.mark.slow
def test_fault_battery_full():
    _check_goals(run_battery(FAULTS))


@pytest.mark.parametrize("kind", ["linear", "nmpc"])
def test_default_settings_do_not_use_a_10m_jump_at_once(kind):
    ctrl = build_controller(kind, "default")
    res = run_episode(Fault("jump", "offset", 10.0, duration=0.5), ctrl, duration=20.0)
    assert res.faulty_used == 0 and res.faulty_offered == 5
    implausible = run_episode(Fault("sp", "setpoint", 1e6), ctrl, duration=20.0)
    assert implausible.faulty_used == 0


def test_derived_defaults_and_their_fallback():
    lin = build_controller("linear", "default")
    gate = lin.screening.gate
    assert 0.5 < gate[0] < 2.0 and 0.5 < gate[1] < 2.0  # 1.1 m, 1.2 rad (defaults.py)
    assert 10.0 < lin.screening.output_max[0] < 1e3 and lin.screening.output_max[1] < 4.0
    # no finite input limits: the constants of earlier releases
    plant = mc.LinearModel(A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
    ctrl = mc.MPCController(plant, mc.MPCSettings(10, 2))
    assert ctrl.screening.gate[0] == LEGACY_GATE
    assert ctrl.screening.output_max[0] == LEGACY_RANGE
    # explicit values win
    fb = mc.FallbackSettings(max_innovation=np.inf, output_min=-5.0, output_max=5.0)
    ctrl = mc.MPCController(plant, mc.MPCSettings(10, 2), fallback=fb)
    assert ctrl.screening.gate is None and ctrl.screening.output_max[0] == 5.0


@pytest.mark.parametrize("kind", ["linear", "nmpc"])
@pytest.mark.parametrize("policy", ["flag", "skip"])
def test_stuck_sensor_is_flagged_and_optionally_skipped(kind, policy):
    ctrl = _rebuild(kind, mc.FallbackSettings(on_stuck_sensor=policy))
    res = run_episode(Fault("stuck", "stuck", start=3.0, duration=5.0, setpoint=2.0), ctrl,
                      duration=12.0)
    assert res.stuck_flags >= 40 and ctrl.counters.stuck_sensor == res.stuck_flags
    flagged = [rec for rec in ctrl.log if rec.stuck_sensor]
    assert all(rec.measurement_ok is (policy == "flag") for rec in flagged)


def _rebuild(kind: str, fb: mc.FallbackSettings):
    if kind == "linear":
        from mpc_casadi.delphin2.presets import delphin2_controller

        return delphin2_controller(fallback=fb)
    from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc

    return delphin2_nmpc(NMPC_FIG2, fallback=fb)


def test_stuck_detector_silent_on_a_live_sensor():
    ctrl = build_controller("linear", "default")
    res = run_episode(Fault("none", "setpoint", 1.0, duration=0.0), ctrl, duration=10.0)
    assert res.stuck_flags == 0


def test_codegen_refuses_the_stuck_skip_policy():
    from mpc_casadi.codegen.generator import generate

    fb = replace(mc.FallbackSettings(), on_stuck_sensor="skip")
    ctrl = _rebuild("linear", fb)
    with pytest.raises(mc.CodegenError, match="on_stuck_sensor"):
        generate(ctrl, "/tmp/never_written_stuck_skip", prefix="x")


# -- thread safety ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["linear", "nmpc"])
def test_one_controller_two_threads_raises_a_typed_error(kind):
    ctrl = build_controller(kind, "default")
    y, r = np.array([0.2, 0.0]), np.array([1.0, 0.0])
    errors: list[BaseException] = []
    barrier = threading.Barrier(2)

    def work() -> None:
        barrier.wait()
        for _ in range(200 if kind == "linear" else 40):
            try:
                ctrl.make_step(y, r)
            except BaseException as exc:  # every kind is checked below
                errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(isinstance(e, mc.ConcurrentUseError) for e in errors)
    assert issubclass(mc.ConcurrentUseError, mc.MpcCasadiError)
    assert ctrl.counters.qp + ctrl.counters.hold + ctrl.counters.shifted_plan + len(errors) == (
        400 if kind == "linear" else 80
    )


def test_a_held_lock_refuses_the_step_and_changes_nothing():
    ctrl = build_controller("linear", "default")
    ctrl.make_step([0.0, 0.0], [1.0, 0.0])
    done = threading.Event()
    release = threading.Event()

    def hold() -> None:
        with ctrl._lock:
            done.set()
            release.wait(5)

    t = threading.Thread(target=hold)
    t.start()
    done.wait(5)
    try:
        with pytest.raises(mc.ConcurrentUseError, match="another thread"):
            ctrl.make_step([0.0, 0.0], [1.0, 0.0])
        with pytest.raises(mc.ConcurrentUseError):
            ctrl.reset()
    finally:
        release.set()
        t.join()
    assert len(ctrl.log) == 1


def test_two_controllers_in_two_threads_keep_working():
    ctrls = [build_controller("linear", "default") for _ in range(2)]
    outs: list[np.ndarray] = [None, None]  # type: ignore[list-item]

    def work(i: int) -> None:
        for _ in range(300):
            outs[i] = ctrls[i].make_step(np.array([0.3, 0.0]), np.array([1.0, 0.0]))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    np.testing.assert_allclose(outs[0], outs[1], rtol=0, atol=1e-12)
    assert all(c.counters.qp == 300 for c in ctrls)


# -- the NMPC estimator and trajectory guess --------------------------------------------------
def _sqrt_controller() -> NMPCController:
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    model = mc.Model(x, u, -ca.sqrt(x) + u, x)
    settings = NMPCSettings(Np=20, dt=0.5, Nc=5, output_weight=1.0, du_weight=0.1, substeps=10)
    limits = InputConstraints(u_min=[0.0], u_max=[2.0], du_min=[-1.0], du_max=[1.0])
    return NMPCController(model, settings, limits, x0=[1.0], u0=[1.0])


def _sqrt_plant(x: float, u: float) -> float:
    for _ in range(50):
        x = max(x + 0.01 * (-np.sqrt(max(x, 0.0)) + u), 0.0)
    return x


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_rti_guess_outside_the_domain_is_reseeded():
    """ẋ = −√x + u: a trajectory guess with x < 0 has no linearisation; it is re-seeded."""
    ctrl = _sqrt_controller()
    x = 1.0
    for _ in range(5):
        x = _sqrt_plant(x, ctrl.make_step([x], [0.5])[0])
    ctrl._Z[:, 0] = -1.0  # the guess leaves the domain (as after a bad QP step)
    for _ in range(40):
        x = _sqrt_plant(x, ctrl.make_step([x], [0.5])[0])
    assert ctrl.reseeds >= 1
    assert all(rec.source == "qp" for rec in ctrl.log[-30:])
    assert abs(x - 0.5) < 0.05


def test_ekf_never_adopts_a_non_finite_or_implausible_estimate():
    ctrl = build_controller("nmpc", "default")
    ekf = ctrl.estimator
    good = ekf.z_hat
    ekf.correct(np.array([np.nan, 0.0]))  # an unscreened NaN reaching the filter
    np.testing.assert_array_equal(ekf.z_hat, good)
    ekf.correct(np.array([1e9, 0.0]))  # would move h(ẑ) outside the plausibility range
    assert np.all(np.isfinite(ekf.z_hat))
    assert ekf.predicted_output()[0] <= ctrl.screening.output_max[0]
    assert ekf.rejected_updates >= 1 and ekf.recovering
    ekf.correct(np.array([0.0, 0.0]))  # the next measurement re-initialises the filter
    assert not ekf.recovering


@pytest.mark.parametrize("value", [1e6, 1e300])
def test_nmpc_recovers_after_absurd_depth_readings(value):
    ctrl = build_controller("nmpc", "default")
    res = run_episode(Fault("absurd", "value", value), ctrl, duration=30.0)
    assert res.recovered and res.faulty_used == 0


# -- NLP answers are checked ------------------------------------------------------------------
def test_ipopt_max_iter_answers_are_checked():
    from mpc_casadi.delphin2.presets import tank_simulator

    base = build_controller("nmpc", "default")
    s = replace(base.settings, solver="ipopt", ipopt_options={"ipopt.max_iter": 1})
    ctrl = NMPCController(base.model, s, base.constraints, x0=base._x0, u0=base._u0,
                          estimator="input")
    sim = tank_simulator()
    for _ in range(30):
        sim.advance(ctrl.make_step(sim.measure(), [1.0, 0.0]))
    tol = ctrl.fallback.max_primal_residual
    applied = [rec for rec in ctrl.log if rec.source == "qp"]
    assert all(rec.primal_residual <= tol for rec in applied)
    assert any(rec.source != "qp" for rec in ctrl.log)  # some answers failed the check
    res = ctrl.nlp.solve(ctrl.estimator.z_hat, np.array([1.0, 0.0]), ctrl.u, *ctrl.trajectory,
                         np.zeros(ctrl.ocp.n_slack))
    assert np.isfinite(res.primal_residual) and np.isfinite(res.dual_residual)
    bad = replace(res, primal_residual=1.0)
    assert not bad.residuals_ok(1e-2)
    assert not replace(res, status=mc.SolverStatus.MAX_ITER, dual_residual=np.nan).residuals_ok(1)


def test_compiled_runtime_refuses_a_second_thread():
    from mpc_casadi.codegen.runtime import compile_controller
    from mpc_casadi.delphin2.presets import delphin2_controller

    rt = compile_controller(delphin2_controller())
    rt.make_step([0.0, 0.0], [1.0, 0.0])
    with rt._lock:
        with pytest.raises(mc.ConcurrentUseError):
            rt.make_step([0.0, 0.0], [1.0, 0.0])
    rt.make_step([0.0, 0.0], [1.0, 0.0])
    assert rt.counters.qp == 2
