import dataclasses
import json

import numpy as np
import pytest

from mpc_casadi.core.errors import ValidationError
from mpc_casadi.delphin2 import Delphin2Parameters, hover_trim
from mpc_casadi.delphin2.nmpc_study import (
    NMPC_FIG2,
    PAPER_TANK_TEST,
    ControllerSpec,
    NMPCTankConfig,
    TankTest,
    delphin2_nmpc,
    format_rows,
    goal_summary,
    model_error_tests,
    pitch_manoeuvre,
    plot_comparison,
    run_tank_test,
    write_rows,
)
from mpc_casadi.delphin2.paper_study import StudyConfig, run_case
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS, Delphin2Tuning


@pytest.mark.parametrize(
    "kwargs",
    [
        {"kind": "fuzzy"},
        {"solver": "newton"},
        {"Np": 5, "Nc": 8},
        {"kind": "linear", "Nc": None},
        {"r": 0.0},
        {"Np": 0},
        {"kind": "linear", "shooting_dt": 0.2},
        {"estimator": "kalman"},
        {"shooting_dt": -0.1},
    ],
)
def test_controller_spec_rejects_bad_values(kwargs):
    with pytest.raises(ValidationError):
        ControllerSpec(**kwargs)


def test_controller_spec_labels_and_linear_tuning():
    lin = ControllerSpec("linear", 100, 8, 12.0, constrained_moves=1, thruster_lag=False)
    assert lin.label == "linear Np=100 du_weight=12 4-state"
    assert lin.linear_tuning() == Delphin2Tuning(
        Np=100, Nc=8, r=12.0, thruster_lag=False, constrained_moves=1
    )
    label = ControllerSpec("linear", 50, 8, 1.25).label
    assert label == "linear Np=50 du_weight=1.25 all-move limits"
    assert NMPC_FIG2.label == "NMPC-RTI Np=50 du_weight=1.25"
    assert ControllerSpec(solver="ipopt", constrained_moves=1).label.endswith("limits on 1")
    coarse = ControllerSpec(shooting_dt=0.2)
    assert coarse.label == "NMPC-RTI Np=50 du_weight=1.25 grid 0.2 s"
    assert coarse.horizon_s == pytest.approx(10.0)
    assert (lin.qp_backend, coarse.qp_backend) == ("hildreth", "qpsolvers:daqp")
    assert ControllerSpec(backend="osqp").qp_backend == "osqp"
    assert ControllerSpec(estimator="output").label.endswith(" output-disturbance EKF")


def test_linear_spec_reproduces_the_study_tank_test():
    # Anchor: the 'linear' spec on the paper's tank test is exactly the study's run.
    test = dataclasses.replace(PAPER_TANK_TEST, duration=40.0)
    row, res = run_tank_test(ControllerSpec("linear", 50, 8, 1.25, constrained_moves=1), test)
    ref, ref_res = run_case(Delphin2Tuning(Np=50, Nc=8, r=1.25), StudyConfig(duration=40.0))
    np.testing.assert_array_equal(res.u, ref_res.u)
    assert row["overshoot_pct"] == ref["overshoot_pct"]
    assert row["settling_s"] == ref["settling_s"]
    assert row["overshoot_pct"] > 25.0  # the linear MPC's large overshoot on the nonlinear plant
    assert row["limit_violations"] == 0
    assert row["at_limit_pct"] > 0  # the thrust floor is hit while the vehicle decelerates


def test_tank_test_setpoint_schedule_and_start():
    test = pitch_manoeuvre(60.0)
    assert test.steps == 600
    np.testing.assert_allclose(test.setpoint(0.0), [3.0, np.deg2rad(30.0)])
    np.testing.assert_allclose(test.setpoint(19.9), [3.0, np.deg2rad(30.0)])
    np.testing.assert_allclose(test.setpoint(20.0), [3.0, np.deg2rad(-30.0)])
    np.testing.assert_allclose(test.setpoint(45.0), [3.0, 0.0])
    np.testing.assert_allclose(test.initial_input(), hover_trim()[1])
    sim = test.simulator()
    np.testing.assert_allclose(sim.x, np.r_[1.0, 0, 0, 0, hover_trim()[1]])
    np.testing.assert_allclose(PAPER_TANK_TEST.initial_input(), ONBOARD_LIMITS.u_min)
    np.testing.assert_allclose(PAPER_TANK_TEST.setpoint(5.0), [1.0, 0.0])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"duration": 0.0},
        {"depth_setpoint": 0.0},
        {"start_depth": -1.0},
        {"pitch_schedule": ((10.0, 5.0), (5.0, 0.0))},
    ],
)
def test_tank_test_rejects_bad_values(kwargs):
    with pytest.raises(ValidationError):
        TankTest(**kwargs)


def test_model_error_tests_vary_only_the_plant():
    tests = model_error_tests()
    p = Delphin2Parameters()
    by = {t.name: t.plant for t in tests}
    assert list(by) == [
        "nominal",
        "buoyancy_-50pct",
        "buoyancy_+50pct",
        "mass_-20pct",
        "mass_+20pct",
        "thruster_lag_x2",
    ]
    assert by["nominal"] == p
    assert by["buoyancy_-50pct"].B == pytest.approx(-2.5)
    assert by["buoyancy_+50pct"].B == pytest.approx(-7.5)
    assert by["mass_+20pct"].M == pytest.approx(1.2 * p.M)
    assert by["thruster_lag_x2"].T_T == pytest.approx(0.86)
    assert all(t.duration == PAPER_TANK_TEST.duration for t in tests)


def test_config_specs_and_validation():
    cfg = NMPCTankConfig(cases=((50, 1.25),))
    kinds = [(s.kind, s.constrained_moves, s.shooting_dt) for s in cfg.specs()]
    assert kinds == [("linear", 1, None), ("linear", None, None), ("nmpc", None, None),
                     ("nmpc", None, 0.2)]
    assert [s.horizon_s for s in cfg.specs()] == pytest.approx([5.0, 5.0, 5.0, 10.0])
    assert len(NMPCTankConfig.quick().specs()) == 3
    with pytest.raises(ValidationError):
        NMPCTankConfig(cases=())
    with pytest.raises(ValidationError):
        NMPCTankConfig(cases=((5, 1.0),))
    with pytest.raises(ValidationError):
        NMPCTankConfig(nmpc_solver="bfgs")
    with pytest.raises(ValidationError):
        NMPCTankConfig(coarse_grid_dt=0.0)


def _row(kind, label, os_, ts, n=50, r=1.25):
    return {"Np": n, "du_weight": r, "kind": kind, "controller": label, "overshoot_pct": os_,
            "settling_s": ts}


def test_goal_summary_says_met_and_not_met():
    rows = [_row("linear", "linear", 30.0, 19.0), _row("nmpc", "NMPC", 2.0, 12.0),
            _row("linear", "linear", 10.0, 15.0, n=100), _row("nmpc", "NMPC", 6.0, 16.0, n=100)]
    rows.append(_row("nmpc", "NMPC slow", 1.0, None))
    lines = goal_summary(rows).splitlines()
    assert len(lines) == 4
    assert lines[1].startswith("  NMPC:") and lines[1].count("[met]") == 2
    assert lines[2].startswith("  NMPC slow:") and "[met]; settling" in lines[2]
    assert lines[2].endswith("[NOT met]")  # never settled
    assert "30.00 % (linear)" in lines[1]
    assert lines[3].count("[NOT met]") == 2


def test_write_rows_and_format(tmp_path):
    rows = [{"a": 1, "b": None}, {"a": 22, "b": 3.5}]
    files = write_rows(rows, tmp_path / "x", "t", config={"k": 1})
    assert files["csv"].read_text().splitlines() == ["a,b", "1,", "22,3.5"]
    assert json.loads(files["json"].read_text())["rows"][1] == {"a": 22, "b": 3.5}
    text = format_rows(rows, ("a", "b"))
    assert text.splitlines()[2].split() == ["1", "-"]


def test_plot_comparison_writes_a_figure(tmp_path):
    test = dataclasses.replace(PAPER_TANK_TEST, duration=3.0)
    _, res = run_tank_test(ControllerSpec("linear", 50, 8, 1.25, constrained_moves=1), test)
    path = plot_comparison({"a": res, "b": res}, tmp_path / "f.png", title="t")
    assert path.stat().st_size > 10_000


def test_delphin2_nmpc_builds_the_spec():
    spec = ControllerSpec("nmpc", 30, 5, 2.0, solver="sqp", shooting_dt=0.2, max_iter=7)
    ctrl = delphin2_nmpc(spec)
    s = ctrl.settings
    assert (s.Np, s.Nc, s.dt, s.shooting_dt, s.solver, s.max_iter) == (30, 5, 0.1, 0.2, "sqp", 7)
    np.testing.assert_allclose(s.vector("du_weight", 2, "inputs"), [2.0, 2.0])
    np.testing.assert_allclose(s.vector("output_weight", 2, "outputs"), [1.0, 1.0])
    assert ctrl.backend_name == "qpsolvers:daqp"
    assert ctrl.estimator.kind == "input"  # a thrust bias: offset-free for buoyancy errors
    assert delphin2_nmpc(ControllerSpec(estimator="output")).estimator.kind == "output"
    np.testing.assert_allclose(ctrl.u, ONBOARD_LIMITS.u_min)
    np.testing.assert_allclose(ctrl.x_hat, [0, 0, 0, 0, 0.7, 0.7])
    np.testing.assert_allclose(ctrl.constraints.du_max, [2.0, 2.0])
    # The NMPC's model is the nonlinear plant itself (quadratic drag): same RHS at a test point.
    from mpc_casadi.delphin2 import delphin2_model

    x, u = np.array([0.5, 0.3, 0.2, -0.1, 3.0, 4.0]), np.array([2.0, 5.0])
    np.testing.assert_allclose(
        np.asarray(ctrl.model.f(x, u)).ravel(), np.asarray(delphin2_model().f(x, u)).ravel()
    )


def test_delphin2_nmpc_rejects_a_linear_spec():
    with pytest.raises(ValidationError):
        delphin2_nmpc(ControllerSpec("linear", 50, 8, 1.25))


def _buoyancy_run(estimator):
    test = dataclasses.replace(model_error_tests()[1], duration=40.0)  # buoyancy −50 %
    assert test.name == "buoyancy_-50pct"
    spec = ControllerSpec("nmpc", 50, 8, 1.25, shooting_dt=0.2, estimator=estimator)
    return run_tank_test(spec, test)


def test_nmpc_preset_is_offset_free_under_a_buoyancy_error():
    row, res = _buoyancy_run("input")
    assert abs(float(np.mean(res.y_true[-100:, 0])) - 1.0) < 0.01
    assert row["limit_violations"] == 0 and row["solved_pct"] == 100.0


def test_output_disturbance_ekf_leaves_a_buoyancy_offset():
    # Depth integrates the force error: an output offset cannot absorb it (measured 0.64 m).
    _, res = _buoyancy_run("output")
    assert float(np.mean(res.y_true[-100:, 0])) - 1.0 > 0.3
