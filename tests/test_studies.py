import os
import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest

from mpc_casadi.cli import main
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller, tank_simulator
from mpc_casadi.sim.closed_loop import run_closed_loop
from mpc_casadi.sim.metrics import step_metrics
from mpc_casadi.studies import Study, StudySpecError, run_study
from mpc_casadi.studies.runner import TIMING_COLUMNS, build_controller, run_case
from mpc_casadi.studies.spec import case_seed

SMALL = Study(
    name="small",
    grid={"Np": [4, 50, 100], "buoyancy_scale": [1.0, 1.5]},
    fixed={"r": 4.0},
    scenario={"duration": 20.0, "setpoints": [[0.0, 1.0, 0.0], [12.0, 1.5, 0.0]]},
)


def _comparable(table: pd.DataFrame) -> pd.DataFrame:
    return table.drop(columns=list(TIMING_COLUMNS)).reset_index(drop=True)


@pytest.fixture(scope="module")
def serial_run(tmp_path_factory):
    return run_study(SMALL, tmp_path_factory.mktemp("serial"), scheduler="serial", progress=False)


def test_small_study_rows_and_failing_case(serial_run):
    t = serial_run.table
    assert len(t) == 6 and serial_run.n_failed == 2 and serial_run.n_run == 6
    bad = t[t["Np"] == 4]
    assert bad["error"].str.contains("Nc must be ≤ Np").all()
    assert bad["overshoot_pct"].isna().all()
    good = t[t["Np"] != 4]
    assert (good["error"] == "").all()
    assert good["limit_violations"].eq(0).all()
    assert good["seg1_overshoot_pct"].notna().all()  # the second set-point has its own metrics
    assert good["median_step_us"].gt(0).all()
    files = serial_run.files
    assert len(pd.read_csv(files["csv"])) == 6 and "traceback" not in pd.read_csv(files["csv"])
    np.testing.assert_array_equal(t["Np"], [4, 4, 50, 50, 100, 100])  # study order


@pytest.mark.parametrize("sched", ["threads", "processes", "local"])
def test_local_schedulers_give_identical_rows(serial_run, tmp_path, sched):
    res = run_study(SMALL, tmp_path, scheduler=sched, workers=2, progress=False)
    assert res.execution.scheduler == sched and res.execution.workers == 2
    pd.testing.assert_frame_equal(_comparable(res.table), _comparable(serial_run.table))


def test_scheduler_address_comes_from_the_environment(monkeypatch):
    from mpc_casadi.studies.schedulers import resolve_scheduler

    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    assert resolve_scheduler(None) == "local"
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://10.0.0.5:8786")
    assert resolve_scheduler(None) == "tcp://10.0.0.5:8786"
    assert resolve_scheduler("serial") == "serial"


@pytest.mark.slow
def test_random_study_on_a_local_cluster_equals_serial(tmp_path):
    from dataclasses import replace
    from pathlib import Path

    import mpc_casadi.studies as st

    study = Study.from_toml(Path(st.__file__).parent / "examples" / "tuning_random.toml")
    study = replace(study, samples=60)
    a = run_study(study, tmp_path / "a", scheduler="serial", progress=False)
    b = run_study(study, tmp_path / "b", scheduler="local", workers=2, progress=False)
    assert a.n_failed == 0 and len(a.table) == 60
    pd.testing.assert_frame_equal(_comparable(a.table), _comparable(b.table))


def test_two_worker_local_cluster_over_tcp_gives_identical_rows(serial_run, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
        protocol="tcp", dashboard_address=":0",
    ) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        res = run_study(SMALL, tmp_path, scheduler=cluster.scheduler_address, progress=False)
    assert res.execution.workers == 2
    assert res.table["worker"].nunique() >= 1
    pd.testing.assert_frame_equal(_comparable(res.table), _comparable(serial_run.table))


def test_interrupted_study_resumes_and_skips_written_cases(serial_run, tmp_path):
    seen = []

    def interrupt(rows):
        seen.extend(rows)
        if len(seen) >= 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(SMALL, tmp_path, scheduler="serial", batch_size=1, progress=False,
                  on_rows=interrupt)
    assert len(list((tmp_path / "parts").glob("part-*.parquet"))) == 2
    # the first two cases written are the failing Np = 4 ones: keep them to test the skip
    res = run_study(SMALL, tmp_path, scheduler="serial", progress=False, retry_failed=False)
    assert res.n_skipped == 2 and res.n_run == 4
    pd.testing.assert_frame_equal(_comparable(res.table), _comparable(serial_run.table))
    again = run_study(SMALL, tmp_path, scheduler="serial", progress=False, retry_failed=False)
    assert again.n_run == 0 and len(again.table) == 6
    retried = run_study(SMALL, tmp_path, scheduler="serial", progress=False)
    assert retried.n_run == 2 and retried.n_failed == 2 and len(retried.table) == 6


def test_case_seed_comes_from_parameters_not_the_salted_hash():
    params = SMALL.cases()[2]
    code = textwrap.dedent(f"""
        from mpc_casadi.studies.spec import case_seed
        print(case_seed({params!r}))
    """)
    seeds = set()
    for salt in ("1", "2"):
        env = dict(os.environ, PYTHONHASHSEED=salt)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=env, check=True)
        seeds.add(int(out.stdout))
    assert seeds == {case_seed(params)}
    assert case_seed(params | {"seed": 1}) != case_seed(params)
    assert case_seed(dict(reversed(list(params.items())))) == case_seed(params)


def test_same_case_in_another_study_gives_the_same_row(serial_run):
    other = Study(name="other", grid={"buoyancy_scale": [1.5]}, fixed={"r": 4.0, "Np": 50},
                  scenario=SMALL.scenario)
    [params] = other.cases()
    row = run_case(params, other.settings())
    ref = serial_run.table.set_index("case_id").loc[row["case_id"]]
    for key in ("overshoot_pct", "settling_s", "final_pitch_deg", "seg1_overshoot_pct"):
        np.testing.assert_equal(row[key], ref[key])
    assert np.isfinite(row["overshoot_pct"])


@pytest.mark.parametrize("tuning,preset", [(ONBOARD, "onboard"), (PAPER_FIG2, "paper")])
def test_neutral_case_equals_the_existing_tank_test(tuning, preset):
    study = Study(preset=preset, scenario={"duration": 60.0})
    [params] = study.cases()
    row = run_case(params, study.settings())
    ctrl = delphin2_controller(tuning)
    res = run_closed_loop(ctrl, tank_simulator(seed=row["case_seed"], u0=ctrl.u), [1.0, 0.0], 600)
    m = step_metrics(res.t, res.y_true[:, 0], 0.0, 1.0)
    assert row["overshoot_pct"] == pytest.approx(m.overshoot_pct, abs=1e-9)
    assert row["settling_s"] == pytest.approx(m.settling_time, abs=1e-9)
    assert row["final_pitch_deg"] == pytest.approx(np.rad2deg(res.y_true[-1, 1]), abs=1e-9)
    assert row["max_iterations"] == res.iterations.max()
    np.testing.assert_allclose(build_controller(params).formulation.E, ctrl.formulation.E)


def _write(tmp_path, text):
    p = tmp_path / "study.toml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize(
    "text,match",
    [
        ("[grid]\nNpp = [1, 2]\n", r"grid\.Npp: unknown parameter 'Npp'"),
        ("[grid]\nNp = [50, 'a']\n", "grid.Np: Np must be int"),
        ("[grid]\nNp = []\n", "grid.Np must be a non-empty list"),
        ("[fixed]\nr = true\n", "fixed: r must be float"),
        ("[study]\nsamples = 3\n[random]\nr = {dist = 'normal', low = 1, high = 2}\n",
         "random.r.dist must be one of"),
        ("[random]\nr = {dist = 'uniform', low = 1, high = 2}\n", "study.samples must be ≥ 1"),
        ("[study]\nsamples = 2\n[random]\nr = {dist = 'uniform', low = 3, high = 2}\n",
         "random.r: low must be ≤ high"),
        ("[study]\npreset = 'fast'\n", "study.preset must be one of"),
        ("[study]\nworkers = 2\n", r"study: unknown key\(s\) \['workers'\]"),
        ("[sweep]\nNp = [1]\n", r"unknown table\(s\) \['sweep'\]"),
        ("[scenario]\nsetpoints = [[5.0, 1.0, 0.0]]\n", "setpoints times must start at 0"),
        ("[scenario]\nsetpoints = [[0.0, 1.0]]\n", r"scenario.setpoints\[0\] must be"),
        ("[fixed]\nr = 2.0\n[grid]\nr = [1.0]\n", "fixed and grid both set 'r'"),
        ("[grid\nNp = [1]\n", "invalid TOML"),
    ],
)
def test_bad_study_files_raise_typed_errors_naming_the_key(tmp_path, text, match):
    with pytest.raises(StudySpecError, match=match):
        Study.from_toml(_write(tmp_path, text))


def test_random_samples_are_reproducible():
    spec = {"r": {"dist": "loguniform", "low": 1.0, "high": 40.0},
            "Np": {"dist": "randint", "low": 40, "high": 60},
            "backend": {"dist": "choice", "values": ["hildreth", "osqp"]}}
    a = Study(random=spec, samples=20, seed=3).cases()
    assert a == Study(random=spec, samples=20, seed=3).cases()
    assert a != Study(random=spec, samples=20, seed=4).cases()
    assert all(1.0 <= c["r"] <= 40.0 and 40 <= c["Np"] <= 60 for c in a)
    assert {c["backend"] for c in a} == {"hildreth", "osqp"}
    grid = Study(grid={"mass_scale": [0.8, 1.2]}, random=spec, samples=3).cases()
    assert len(grid) == 6


def test_cli_sweep_runs_a_toml_study(tmp_path, capsys):
    path = _write(tmp_path, """
        [study]
        name = "cli"
        [scenario]
        duration = 15.0
        [grid]
        r = [4.0, 12.0]
    """)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", "serial",
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "2 cases (2 run, 0 already done, 0 failed)" in text
    assert len(pd.read_parquet(out / "results.parquet")) == 2
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", "serial",
                 "--no-progress"]) == 0
    assert "(0 run, 2 already done" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args,match",
    [
        (["missing.toml"], "cannot read study file"),
        (["BAD", "--scheduler", "slurm"], "scheduler must be one of"),
        (["BAD_KEY"], r"grid\.Npp: unknown parameter 'Npp'"),
    ],
)
def test_cli_sweep_errors_are_one_line(tmp_path, capsys, args, match):
    import re

    good = _write(tmp_path, "[grid]\nr = [4.0]\n")
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid]\nNpp = [1]\n")
    args = [str(good) if a == "BAD" else str(bad) if a == "BAD_KEY" else a for a in args]
    if args[0] == "missing.toml":
        args[0] = str(tmp_path / "missing.toml")
    assert main(["sweep", *args, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mpc-casadi sweep: error:")
    assert re.search(match, err)


def test_example_studies_parse():
    from pathlib import Path

    import mpc_casadi.studies as st

    folder = Path(st.__file__).parent / "examples"
    files = sorted(folder.glob("*.toml"))
    assert files
    for f in files:
        assert Study.from_toml(f).cases()


def test_mc_study_runs_a_study_and_the_core_does_not_import_dask(tmp_path):
    code = "import sys, mpc_casadi; print('distributed' in sys.modules, 'pyarrow' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
    import mpc_casadi as mc

    res = mc.study(Study(scenario={"duration": 5.0}), tmp_path, scheduler="serial",
                   progress=False)
    assert res.n_cases == 1 and res.table["error"].iloc[0] == ""
    assert res.files["parquet"].exists() and res.cores_used > 0
