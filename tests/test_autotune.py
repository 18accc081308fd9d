"""Automatic tuning with optuna: spec, objectives, Pareto front, resume, CLI, parallel trials."""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpc_casadi.studies as st
from mpc_casadi.cli import main
from mpc_casadi.studies import StudySpecError
from mpc_casadi.studies.autotune import TuneSpec, _pareto_mask, run_tuning

EXAMPLE = Path(st.__file__).parent / "examples" / "tunings" / "cart.toml"


def _tiny(**kw):
    spec = TuneSpec.from_toml(EXAMPLE)
    args = dict(name="tiny", trials=4, scenario={"duration": 2.0, "setpoints": [[0.0, 0.5]]},
                plant_grid={"mass_scale": [0.8, 1.2]})
    from dataclasses import replace

    return replace(spec, **(args | kw))


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    out = tmp_path_factory.mktemp("tune")
    return run_tuning(_tiny(), out, progress=False), out


def test_a_tuning_scores_the_worst_plant_and_marks_the_pareto_front(tuned):
    res, out = tuned
    t = res.to_frame()
    assert len(t) == 4 and res.n_new == 4 and res.spec.plant_count() == 2
    assert {"Np", "Nc", "du_weight", "worst_overshoot_pct", "worst_settling_s"} <= set(t)
    # the worst case is the max over the evaluated rows of each trial
    rows = pd.concat(pd.read_parquet(p) for p in out.glob("trial_rows_*/parts/*.parquet"))
    assert len(rows) == 8
    for _, tr in t.iterrows():
        r = rows[rows["trial"] == tr["trial"]]
        assert math.isclose(tr["worst_overshoot_pct"], r["overshoot_pct"].max())
    feas = (t["worst_overshoot_pct"] <= 5.0) & (t["worst_settling_s"] <= 2.0)
    assert (t["feasible"] == feas).all()
    v = t[["worst_overshoot_pct", "worst_settling_s"]].to_numpy()
    for i in np.flatnonzero(~t["pareto"].to_numpy()):  # every non-Pareto trial is dominated
        assert np.any(np.all(v <= v[i], axis=1) & np.any(v < v[i], axis=1))
    assert "TuningResult('tiny': 4 trials" in repr(res) and "best:" in repr(res)
    for key in ("trials", "best_csv", "best_json", "pareto", "journal"):
        assert res.files[key].exists()
    assert json.loads(res.files["best_json"].read_text())
    ax = res.plot()
    assert "overshoot" in ax.get_ylabel() and "[s]" in ax.get_xlabel()
    assert ax.get_legend() is not None


def test_a_tuning_resumes_from_its_journal(tuned, tmp_path):
    res, out = tuned
    again = run_tuning(_tiny(), out, trials=5, progress=False)
    assert again.n_new == 1 and len(again.table) == 5
    pd.testing.assert_frame_equal(again.table.iloc[:4].drop(columns=["pareto", "cpu_s"]),
                                  res.table.drop(columns=["pareto", "cpu_s"]))


def test_pareto_mask():
    v = np.array([[1.0, 5.0], [2.0, 2.0], [3.0, 3.0], [5.0, 1.0], [1.0, 5.0]])
    assert _pareto_mask(v).tolist() == [True, True, False, True, True]


@pytest.mark.parametrize(
    "kw,match",
    [
        (dict(search={}), "tune.search must name"),
        (dict(objectives=("speed",)), "tune.objectives must be"),
        (dict(sampler="cma"), "tune.sampler must be one of"),
        (dict(max_overshoot_pct=math.nan), "spec.max_overshoot_pct must be"),
        (dict(search={"Npp": {"dist": "randint", "low": 1, "high": 3}}), "unknown parameter"),
        (dict(fixed={"du_weight": 1.0}), "search and fixed/plant_grid both set"),
        (dict(scenario={"duration": math.inf, "setpoints": [[0.0, 1.0]]}), "finite"),
    ],
)
def test_bad_tuning_specs_are_typed_errors(kw, match):
    with pytest.raises(StudySpecError, match=match):
        _tiny(**kw)


def test_cli_tune_writes_the_pareto_figure_and_best_tunings(tmp_path, capsys):
    text = EXAMPLE.read_text().replace("trials = 30", "trials = 2").replace(
        "duration = 6.0", "duration = 1.5").replace("[0.7, 1.0, 1.3]", "[1.0]")
    spec = tmp_path / "t.toml"
    spec.write_text(text)
    out = tmp_path / "o"
    assert main(["tune", str(spec), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "TuningResult('cart_tune': 2 trials" in printed and "pareto.png" in printed
    assert (out / "pareto.png").exists() and (out / "best_tunings.csv").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text("")
    assert main(["tune", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "empty tuning file" in err


def test_parallel_trials_run_as_dask_tasks_on_the_shared_journal(tmp_path):
    res = run_tuning(_tiny(trials=4), tmp_path, workers=2, scheduler="local", progress=False)
    assert len(res.table) == 4 and res.table["trial"].tolist() == [0, 1, 2, 3]
    assert any("parallel Dask tasks" in n for n in res.notes)
