"""Studies of any model and controller: case factories, Latin hypercubes, compiled steps."""

import numpy as np
import pandas as pd
import pytest

from mpc_casadi.studies import Study, StudySpecError, run_study
from mpc_casadi.studies.examples.cart import CART, DT, build_cart_case
from mpc_casadi.studies.runner import TIMING_COLUMNS

CART_REF = "mpc_casadi.studies.examples.cart:CART"
TIMING = [*TIMING_COLUMNS, "controller_step"]
SC = {"duration": 1.0, "setpoints": [[0.0, 1.0]]}


def _cart_study(**kw):
    args = dict(
        name="cart", factory=CART_REF, sampling="lhs", samples=3, seed=1,
        scenario={"duration": 3.0, "setpoints": [[0.0, 0.5], [1.5, -0.2]]},
        grid={"controller": ["linear", "nmpc"]},
        random={"du_weight": {"dist": "loguniform", "low": 0.3, "high": 3.0},
                "mass_scale": {"dist": "uniform", "low": 0.8, "high": 1.2}},
    )
    return Study(**(args | kw))


@pytest.fixture(scope="module")
def cart_run(tmp_path_factory):
    return run_study(_cart_study(), tmp_path_factory.mktemp("cart"), scheduler="serial",
                     progress=False)


def test_a_factory_study_runs_linear_and_nonlinear_controllers(cart_run):
    t = cart_run.table
    assert len(t) == 6 and cart_run.n_failed == 0, t["error"].tolist()
    assert set(t["controller"]) == {"linear", "nmpc"}
    assert t["overshoot_pct"].notna().all() and t["seg1_overshoot_pct"].notna().all()
    assert t["limit_violations"].eq(0).all() and t["at_limit_pct"].between(0, 100).all()
    assert (t["controller_cpu_s"] > 0).all() and (t["plant_cpu_s"] > 0).all()
    # each controller ran on the varied plant: the final position tracks -0.2 m
    np.testing.assert_allclose(t["seg1_final_y"], -0.2, atol=0.08)


def test_latin_hypercube_puts_one_sample_in_each_stratum():
    cases = _cart_study(samples=8, grid={}).cases()
    du = np.log(np.array([c["du_weight"] for c in cases]) / 0.3) / np.log(10.0)
    ms = (np.array([c["mass_scale"] for c in cases]) - 0.8) / 0.4
    for q in (du, ms):
        assert sorted(np.floor(q * 8).astype(int)) == list(range(8))
    assert cases == _cart_study(samples=8, grid={}).cases()  # reproducible
    assert cases != _cart_study(samples=8, grid={}, seed=2).cases()


def test_factory_objects_and_functions_through_the_api_give_the_same_rows(cart_run, tmp_path):
    def cart_function(params):
        return build_cart_case(params)

    cart_function.dt = DT
    expected = cart_run.table.drop(columns=[*TIMING, "case_id"]).reset_index(drop=True)
    for i, fac in enumerate((CART, cart_function)):
        study = _cart_study(factory=fac)
        if fac is cart_function:  # a bare function has no defaults: give them
            study = _cart_study(factory=fac, fixed={k: v for k, v in CART.defaults.items()
                                                    if k not in ("controller", "du_weight",
                                                                 "mass_scale")})
        res = run_study(study, tmp_path / str(i), scheduler="threads", workers=2,
                        progress=False)
        got = res.table.drop(columns=[*TIMING, "case_id"]).reset_index(drop=True)
        pd.testing.assert_frame_equal(got[expected.columns], expected, check_dtype=False)


def test_the_compiled_step_gives_the_same_closed_loop_and_each_row_says_which_ran(
    cart_run, tmp_path
):
    res = run_study(_cart_study(controller_step="compiled"), tmp_path, scheduler="serial",
                    progress=False)
    t = res.table
    lin = t["controller"] == "linear"
    assert (t.loc[lin, "controller_step"] == "compiled").all()
    assert t.loc[~lin, "controller_step"].str.startswith("python (NMPCController").all()
    ref = cart_run.table
    assert (ref["controller_step"] == "python").all()  # auto: 1 case per controller, no build
    for col in ("overshoot_pct", "settling_s", "seg1_final_y", "iae"):
        np.testing.assert_allclose(t[col], ref[col], rtol=1e-6, atol=1e-8)


def test_delphin2_presets_are_one_factory_among_others(tmp_path):
    from mpc_casadi.studies.delphin2_factory import DELPHIN2_FACTORY

    kw = dict(name="d2", grid={"r": [4.0, 12.0]}, scenario={"duration": 5.0})
    a = run_study(Study(**kw), tmp_path / "a", scheduler="serial", progress=False).table
    b = run_study(Study(**kw, factory="delphin2"), tmp_path / "b", scheduler="serial",
                  progress=False).table
    pd.testing.assert_frame_equal(a.drop(columns=TIMING), b.drop(columns=TIMING))
    setup = DELPHIN2_FACTORY.build({"r": 4.0})
    assert setup.controller.settings.Np == 100 and setup.simulator.dt == 0.1


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(factory="no_such_module:f"), "cannot import 'no_such_module'"),
        (dict(factory="mpc_casadi.studies.examples.cart:NOPE"), "has no attribute 'NOPE'"),
        (dict(factory="cart"), "must be 'module:function'"),
        (dict(factory=CART_REF, grid={"Npp": [1]}, scenario=SC), r"grid.Npp: unknown parameter"),
        (dict(factory=CART_REF, grid={"Np": [1.5]}, scenario=SC), "Np must be int"),
        (dict(factory=CART_REF, preset="paper"), "preset is for the Delphin2 factory only"),
        (dict(factory=CART_REF), "a factory study needs set-points"),
        (dict(factory=CART_REF, scenario={"duration": 0.01, "setpoints": [[0.0, 1.0]]}),
         r"at least one control period \(0.05 s\)"),
        (dict(factory=len), "needs a control period"),
        (dict(sampling="sobol"), "study.sampling must be one of"),
    ],
)
def test_factory_spec_errors_are_typed(kw, match):
    with pytest.raises(StudySpecError, match=match):
        Study(**kw)


def test_study_result_repr_plot_frame_and_maps(cart_run, tmp_path):
    text = repr(cart_run)
    assert text.startswith("StudyResult('cart': 6 cases") and "overshoot [%]" in text
    assert "controller step: python 6" in text
    frame = cart_run.to_frame()
    frame["overshoot_pct"] = -1.0
    assert (cart_run.table["overshoot_pct"] >= 0).all()  # a copy
    ax = cart_run.plot()
    assert "overshoot" in ax.get_ylabel() and "[s]" in ax.get_xlabel()
    assert ax.get_legend() is not None and ax.get_title()
    (path,) = cart_run.write_maps(tmp_path)
    assert path.name == "map_du_weight_mass_scale.png" and path.stat().st_size > 0


def test_cli_sweep_prints_a_summary_table_and_writes_maps(tmp_path, capsys):
    from mpc_casadi.cli import main

    spec = tmp_path / "s.toml"
    spec.write_text(
        '[study]\nname = "m"\nfactory = "mpc_casadi.studies.examples.cart:CART"\n'
        '[scenario]\nduration = 1.0\nsetpoints = [[0.0, 0.2]]\n'
        '[grid]\ndu_weight = [0.5, 2.0]\nmass_scale = [0.9, 1.1]\n'
    )
    out = tmp_path / "o"
    assert main(["sweep", str(spec), "--out", str(out), "--scheduler", "serial",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "4 cases (4 run" in printed and "settling [s]" in printed and "median" in printed
    assert "controller step: python (4 cases)" in printed
    assert (out / "map_du_weight_mass_scale.png").exists()


def test_the_nmpc_factory_with_default_ekf_settings_equals_the_controllers_own_ekf():
    from mpc_casadi.delphin2.model import delphin2_model
    from mpc_casadi.delphin2.presets import ONBOARD_LIMITS
    from mpc_casadi.nmpc import NMPCController
    from mpc_casadi.studies.delphin2_factory import NMPC_DEFAULTS, delphin2_nmpc_case

    setup = delphin2_nmpc_case.build(dict(NMPC_DEFAULTS) | {"Np": 20, "Nc": 4})
    ours = setup.controller
    u0 = np.asarray(ONBOARD_LIMITS.u_min, dtype=float)
    ref = NMPCController(delphin2_model(None, thruster_lag=True), ours.settings,
                         constraints=ONBOARD_LIMITS, x0=np.r_[0.0, 0.0, 0.0, 0.0, u0], u0=u0,
                         estimator="input")
    sim = setup.simulator
    y = sim.measure()
    for _ in range(15):
        u = ours.make_step(y, [1.0, 0.0])
        np.testing.assert_allclose(u, ref.make_step(y, [1.0, 0.0]), atol=1e-10)
        y = sim.make_step(u)
