import numpy as np
import pandas as pd
import pytest

from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, Delphin2Tuning, delphin2_controller
from mpc_casadi.sim.simulator import Simulator
from mpc_casadi.studies import Study, StudySpecError
from mpc_casadi.studies.maps import pivot, plot_maps
from mpc_casadi.studies.poles import closed_loop_matrix, spectral_radius, unconstrained_gain
from mpc_casadi.studies.tuning import TuningSpec, assess, pareto_front, screen_by_poles


@pytest.mark.parametrize("tuning", [PAPER_FIG2, ONBOARD, Delphin2Tuning(Np=25)])
def test_closed_loop_poles_obey_the_separation_principle(tuning):
    c = delphin2_controller(tuning)
    obs = c.observer.model
    K = unconstrained_gain(c)
    e = np.abs(np.linalg.eigvals(closed_loop_matrix(c)))
    sep = np.abs(np.concatenate([np.linalg.eigvals(obs.A - obs.B @ K),
                                 np.linalg.eigvals(obs.A - c.observer.L @ obs.C)]))
    np.testing.assert_allclose(np.sort(e), np.sort(sep), atol=1e-9)


@pytest.mark.parametrize("tuning,stable", [(ONBOARD, True), (Delphin2Tuning(Np=25), False)])
def test_spectral_radius_predicts_the_unconstrained_linear_loop(tuning, stable):
    free = InputConstraints.unconstrained(2)
    c = delphin2_controller(tuning, constraints=free, u0=[0.0, 0.0])
    rho = spectral_radius(c)
    assert (rho < 1) == stable
    sim = Simulator(c.plant, 0.1, np.r_[0.2, np.zeros(c.plant.nx - 1)])
    y = sim.measure()
    peak = []
    for _ in range(3000):
        y = sim.make_step(c.make_step(y, [0.0, 0.0]))
        peak.append(np.max(np.abs(sim.x)))
    late, early = max(peak[2500:]), max(peak[:500])
    assert (late < 1e-2 * early) if stable else (late > 10 * early)


def test_closed_loop_matrix_checks_the_plant():
    c = delphin2_controller(ONBOARD)
    with pytest.raises(ValidationError, match="discrete"):
        closed_loop_matrix(c, c.plant.__class__(c.plant.A, c.plant.B, c.plant.C))
    from mpc_casadi.core.linear_model import LinearModel

    with pytest.raises(DimensionError, match="1 inputs"):
        closed_loop_matrix(c, LinearModel(np.eye(2) * 0.5, np.ones((2, 1)), np.eye(2), 0.1))


def test_pole_screen_keeps_the_onboard_tuning_and_drops_np_25():
    spec = TuningSpec(points=2)
    df = screen_by_poles([{"Np": 100, "r": 12.0}, {"Np": 25, "r": 12.0}], spec.plant_set())
    assert df["pole_stable"].tolist() == [True, False]
    assert df["worst_radius"].iloc[1] > 1.0


def test_pareto_front_and_assessment():
    f = pd.DataFrame({"a": [1.0, 2.0, 3.0, 1.0, np.inf], "b": [3.0, 2.0, 1.0, 4.0, 0.0]})
    assert pareto_front(f, ("a", "b")).tolist() == [True, True, True, False, False]
    rows = []
    for np_, over, settle, stable in ((50, [1.0, 4.0], [10.0, 18.0], [True, True]),
                                      (80, [1.0, 6.0], [10.0, 12.0], [True, True]),
                                      (90, [1.0, 1.0], [10.0, np.nan], [True, False])):
        for k in range(2):
            rows.append({"case_id": f"{np_}{k}", "Np": np_, "r": 4.0, "overshoot_pct": over[k],
                         "settling_s": settle[k], "stable": stable[k], "error": "",
                         "rate_reversals": 0, "final_pitch_deg": -0.1})
    a = assess(pd.DataFrame(rows), TuningSpec()).set_index("Np")
    assert a["meets_spec"].to_dict() == {50: True, 80: False, 90: False}
    assert a.loc[50, "worst_overshoot_pct"] == 4.0 and a.loc[90, "worst_settling_s"] == np.inf
    with pytest.raises(ValidationError, match="buoyancy range"):
        TuningSpec(buoyancy=(1.5, 0.5))


def test_maps_pivot_and_plot(tmp_path):
    t = pd.DataFrame({"x": [1.0, 2.0, 1.0, 2.0], "y": [0.5, 0.5, 1.0, 1.0],
                      "overshoot_pct": [1.0, 2.0, 3.0, 4.0], "settling_s": [5.0, np.nan, 6, 7],
                      "stable": [True, False, True, True], "error": ["", "", "", "boom"]})
    xs, ys, Z = pivot(t, "x", "y", "overshoot_pct")
    np.testing.assert_array_equal(ys, [0.5, 1.0])
    np.testing.assert_array_equal(xs, [1.0, 2.0])
    np.testing.assert_array_equal(Z, [[1.0, 2.0], [3.0, np.nan]])  # the failed case is NaN
    out = plot_maps(t, "x", "y", tmp_path / "m.png", marks={"nominal": (1.0, 1.0)})
    assert out.stat().st_size > 10_000
    with pytest.raises(ValidationError, match="'nope'"):
        pivot(t, "x", "y", "nope")


def test_points_combine_with_the_grid_and_are_validated(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[[points]]\nNp = 60\nr = 3.0\n[[points]]\nNp = 80\n"
                 "[grid]\nmass_scale = [0.8, 1.2]\n")
    cases = Study.from_toml(p).cases()
    assert [(c["Np"], c["r"], c["mass_scale"]) for c in cases] == [
        (60, 3.0, 0.8), (60, 3.0, 1.2), (80, 12.0, 0.8), (80, 12.0, 1.2)]
    p.write_text("[[points]]\nNpx = 60\n")
    with pytest.raises(StudySpecError, match=r"points\[0\]: unknown parameter 'Npx'"):
        Study.from_toml(p)


def test_study_rows_carry_the_pole_test_when_asked():
    from mpc_casadi.studies.runner import run_case

    study = Study(grid={"mass_scale": [0.8]}, fixed={"buoyancy_scale": 1.5}, poles=True,
                  scenario={"duration": 5.0})
    [params] = study.cases()
    row = run_case(params, study.settings())
    screen = screen_by_poles([{"Np": 100, "r": 12.0}], [{"buoyancy_scale": 1.5, "mass_scale": 0.8}])
    assert row["error"] == ""
    assert row["spectral_radius"] == pytest.approx(screen["worst_radius"].iloc[0], abs=1e-12)
    row = run_case(params, Study(scenario={"duration": 5.0}).settings())
    assert np.isnan(row["spectral_radius"])
