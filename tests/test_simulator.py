import casadi as ca
import numpy as np
import pytest

from mpc_casadi import LinearModel, Model
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller, tank_simulator
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.sim.closed_loop import run_closed_loop
from mpc_casadi.sim.simulator import SensorSettings, Simulator
from mpc_casadi.studies.plant import surface_projection_function


def _tank(plant_step, casadi_projection=False, seed=3):
    ref = tank_simulator(seed=seed)
    proj = surface_projection_function(6) if casadi_projection else ref.projection
    return Simulator(
        ref.model, ref.dt, ref.x0, substeps=ref.substeps, projection=proj,
        sensors=ref.sensors, plant_step=plant_step,
    )


def _modes():
    import shutil

    return ["fused", "c"] if shutil.which("gcc") or shutil.which("cc") else ["fused"]


@pytest.mark.parametrize("tuning", [PAPER_FIG2, ONBOARD], ids=["paper", "onboard"])
@pytest.mark.parametrize("casadi_projection", [False, True], ids=["py_proj", "ca_proj"])
@pytest.mark.parametrize("mode", _modes())
def test_fast_plant_steps_give_todays_trajectories(tuning, casadi_projection, mode, tmp_path,
                                                   monkeypatch):
    monkeypatch.setenv("MPC_CASADI_CACHE", str(tmp_path))
    ref = run_closed_loop(delphin2_controller(tuning), _tank("integrator"), [1.0, 0.0], 600)
    sim = _tank(mode, casadi_projection)
    assert sim.step_mode == mode
    res = run_closed_loop(delphin2_controller(tuning), sim, [1.0, 0.0], 600)
    assert np.max(np.abs(res.x_plant - ref.x_plant)) <= 1e-9
    assert np.max(np.abs(res.y_meas - ref.y_meas)) <= 1e-9
    assert np.max(np.abs(res.u - ref.u)) <= 1e-9
    assert np.any(ref.x_plant[:, 0] == 0.0)  # the surface projection was active


def test_default_plant_step_is_fused_for_rk_and_integrator_otherwise():
    m = tank_simulator().model
    assert Simulator(m, 0.1, np.zeros(6)).step_mode == "fused"
    assert Simulator(m, 0.1, np.zeros(6), integrator="cvodes").step_mode == "integrator"
    with pytest.raises(ValidationError, match="plant_step"):
        Simulator(m, 0.1, np.zeros(6), plant_step="jit")
    with pytest.raises(ValidationError, match="integrator='rk'"):
        Simulator(m, 0.1, np.zeros(6), integrator="cvodes", plant_step="c")


def test_compiled_step_is_shared_by_plants_that_differ_only_in_numbers(tmp_path, monkeypatch):
    if "c" not in _modes():
        pytest.skip("no C compiler")
    from mpc_casadi.delphin2.model import delphin2_model
    from mpc_casadi.delphin2.parameters import Delphin2Parameters
    from mpc_casadi.sim import simulator as simmod

    monkeypatch.setenv("MPC_CASADI_CACHE", str(tmp_path))
    monkeypatch.setattr(simmod, "_PERIOD_CACHE", {})
    heavier = delphin2_model(Delphin2Parameters(M=200.0, B=-7.0))
    runs = {}
    for mode in ("c", "integrator"):
        sim = Simulator(heavier, 0.1, np.zeros(6), plant_step=mode)
        runs[mode] = np.array([sim.make_step([3.0 + np.sin(k), 2.0]) for k in range(100)])
    Simulator(delphin2_model(Delphin2Parameters()), 0.1, np.zeros(6), plant_step="c")
    assert len(list(tmp_path.glob("plant_*.so"))) == 1  # one library for both parameter sets
    np.testing.assert_allclose(runs["c"], runs["integrator"], atol=1e-12)
    damped = delphin2_model(Delphin2Parameters(), plant_damping=True)  # another structure
    Simulator(damped, 0.1, np.zeros(6), plant_step="c")
    assert len(list(tmp_path.glob("plant_*.so"))) == 2
    monkeypatch.setattr(simmod, "_PERIOD_CACHE", {})  # a new process: loads, does not compile
    mtime = {p: p.stat().st_mtime_ns for p in tmp_path.glob("plant_*.so")}
    Simulator(heavier, 0.1, np.zeros(6), plant_step="c")
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("plant_*.so")} == mtime


def test_lift_constants_evaluates_exactly_as_the_original():
    from mpc_casadi.sim.simulator import lift_constants

    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [ca.vertcat(3.5 * ca.sin(x[0]) + 0.25, ca.fmax(x[1], -1.5) / 7.0)])
    lifted, c = lift_constants(f)
    assert lifted.n_in() == 2 and c.size >= 4
    for v in ([0.3, -2.0], [1.7, 4.0]):
        np.testing.assert_array_equal(np.array(lifted(v, c)), np.array(f(v)))


def test_replace_model_keeps_the_fast_step():
    from mpc_casadi.delphin2.model import delphin2_model
    from mpc_casadi.delphin2.parameters import Delphin2Parameters

    a, b = _tank("integrator"), _tank("fused", casadi_projection=True)
    changed = delphin2_model(Delphin2Parameters(B=-7.5))
    for sim in (a, b):
        for _ in range(5):
            sim.make_step([3.0, 3.0])
        sim.replace_model(changed)
        for _ in range(5):
            sim.make_step([3.0, 3.0])
    assert b.step_mode == "fused"
    np.testing.assert_allclose(b.x, a.x, atol=1e-12)


def _mass_spring():
    A = np.array([[0.0, 1.0], [-2.0, -0.4]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    return LinearModel(A, B, C)


def test_continuous_linear_plant_is_simulated_exactly():
    lin = _mass_spring()
    sim = Simulator(lin, 0.1, [0.5, 0.0], substeps=4)
    assert sim.step_mode == "linear" and sim.model.linear is lin
    d = lin.discretize(0.1)
    x = np.array([0.5, 0.0])
    for k in range(50):
        u = [np.sin(0.1 * k)]
        y = sim.make_step(u)
        x = d.A @ x + d.B @ np.asarray(u)
        np.testing.assert_allclose(sim.x, x, atol=1e-12)
        np.testing.assert_allclose(y, d.C @ x, atol=1e-12)
    # the same plant as a CasADi model with the RK4 integrator agrees to RK4 accuracy
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    nl = Model(xs, us, ca.mtimes(ca.DM(lin.A), xs) + ca.mtimes(ca.DM(lin.B), us), xs[0])
    sim2 = Simulator(nl, 0.1, [0.5, 0.0], substeps=4)
    for k in range(50):
        sim2.make_step([np.sin(0.1 * k)])
    np.testing.assert_allclose(sim2.x, sim.x, atol=1e-6)


def test_discrete_linear_plant_noise_offset_and_seed():
    d = _mass_spring().discretize(0.05)
    sens = SensorSettings(noise_std=0.01, offset=0.2, seed=7)
    a = Simulator(d, 0.05, [0.0, 0.0], sensors=sens)
    b = Simulator(d, 0.05, [0.0, 0.0], sensors=sens)
    quiet = Simulator(d, 0.05, [0.0, 0.0], sensors=SensorSettings(offset=0.2))
    ya = [a.make_step([1.0]) for _ in range(100)]
    yb = [b.make_step([1.0]) for _ in range(100)]
    yq = [quiet.make_step([1.0]) for _ in range(100)]
    np.testing.assert_array_equal(ya, yb)
    noise = np.asarray(ya) - np.asarray(yq)
    assert 0.005 < noise.std() < 0.02 and abs(noise.mean()) < 0.005
    x = np.zeros(2)
    for _ in range(100):
        x = d.A @ x + d.B @ np.array([1.0])
    np.testing.assert_allclose(quiet.x, x, atol=1e-12)
    assert yq[-1][0] == pytest.approx(x[0] + 0.2)
    with pytest.raises(ValidationError, match=r"dt=0\.05"):
        Simulator(d, 0.1, [0.0, 0.0])


def test_linear_plant_in_closed_loop_tracks_with_offset_free_mpc():
    d = _mass_spring().discretize(0.05)
    ctrl = MPCController(d, MPCSettings(Np=40, Nc=4, du_weight=0.1),
                         InputConstraints(-3.0, 3.0, -0.5, 0.5), backend="hildreth")
    sim = Simulator(d, 0.05, [0.0, 0.0], sensors=SensorSettings(offset=0.1))
    res = run_closed_loop(ctrl, sim, [0.5], 300)
    assert res.y_meas[-1, 0] == pytest.approx(0.5, abs=1e-3)  # offset-free on the measurement
    assert res.y_true[-1, 0] == pytest.approx(0.4, abs=1e-3)
    assert res.limit_violations() == 0
