"""Studies under faults: dead workers, unreadable part files, failed rows, bad specs."""

import math
import os
import signal
import textwrap

import pandas as pd
import pytest

from mpc_casadi.cli import main
from mpc_casadi.studies import Study, StudySpecError, run_study
from mpc_casadi.studies.runner import TIMING_COLUMNS

TINY = Study(
    name="tiny",
    grid={"r": [4.0, 12.0], "buoyancy_scale": [0.8, 1.0, 1.2]},
    scenario={"duration": 3.0},
)


def _comparable(table: pd.DataFrame) -> pd.DataFrame:
    return table.drop(columns=list(TIMING_COLUMNS)).reset_index(drop=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return run_study(TINY, tmp_path_factory.mktemp("ref"), scheduler="serial", progress=False)


def test_killing_a_worker_retries_its_cases_and_never_aborts(reference, tmp_path):
    killed: list[int] = []

    def kill_a_worker(rows):
        if not killed:
            pid = int(rows[0]["worker"].rsplit(":", 1)[1])
            assert pid != os.getpid()
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    study = Study(name="kill", grid=dict(TINY.grid) | {"r": [4.0, 8.0, 12.0, 16.0]},
                  scenario={"duration": 3.0})
    res = run_study(study, tmp_path, scheduler="local", workers=2, batch_size=1,
                    progress=False, on_rows=kill_a_worker)
    assert killed
    assert len(res.table) == 12 and res.n_failed == 0
    assert (res.table["error"] == "").all()
    sub = res.table[res.table["r"].isin([4.0, 12.0])]
    pd.testing.assert_frame_equal(_comparable(sub), _comparable(reference.table))


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_unreadable_part_files_are_quarantined_and_their_cases_rerun(
    reference, tmp_path, damage
):
    run_study(TINY, tmp_path, scheduler="serial", batch_size=2, progress=False)
    parts = sorted((tmp_path / "parts").glob("part-*.parquet"))
    assert len(parts) == 3
    victim = parts[1]
    data = victim.read_bytes()
    victim.write_bytes({"truncated": data[: len(data) // 2], "empty": b"",
                        "garbage": b"not parquet at all" * 10}[damage])
    res = run_study(TINY, tmp_path, scheduler="serial", progress=False)
    assert res.n_run == 2 and res.n_skipped == 4 and res.n_failed == 0
    moved = tmp_path / "quarantine" / victim.name
    assert moved.exists() and not victim.exists()
    assert any(str(moved) in n for n in res.notes)
    assert "1 unreadable part file(s) quarantined" in res.summary()
    pd.testing.assert_frame_equal(_comparable(res.table), _comparable(reference.table))


def test_failed_rows_are_retried_on_resume_and_always_counted(tmp_path):
    study = Study(name="fails", grid={"Np": [4, 50]}, scenario={"duration": 2.0})
    first = run_study(study, tmp_path, scheduler="serial", progress=False)
    assert first.n_failed == 1 and "1 failed" in first.summary()
    kept = run_study(study, tmp_path, scheduler="serial", progress=False, retry_failed=False)
    assert kept.n_run == 0 and kept.n_failed == 1 and "0 failed" not in kept.summary()
    again = run_study(study, tmp_path, scheduler="serial", progress=False)
    assert again.n_run == 1 and again.n_skipped == 1 and again.n_failed == 1
    assert len(again.table) == 2  # the retried case's new row replaces the old one


def _write(tmp_path, text):
    p = tmp_path / "study.toml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize(
    "text,match",
    [
        ("", "empty study file"),
        ("# only a comment\n", "empty study file"),
        ("[scenario]\nduration = nan\n", "scenario.duration must be a finite number"),
        ("[scenario]\nduration = inf\n", "scenario.duration must be a finite number"),
        ("[scenario]\nduration = 0.05\n", "at least one control period"),
        ("[study]\nname = '../../escape'\n", "study.name must be a plain file name"),
        ("[study]\nname = '/tmp/x'\n", "study.name must be a plain file name"),
        ("[study]\nname = '..'\n", "study.name must be a plain file name"),
        ("[fixed]\nr = nan\n", "fixed: r must be finite"),
        ("[grid]\nbuoyancy_scale = [1.0, inf]\n", "buoyancy_scale must be finite"),
        ("[study]\nsamples = 2\n[random]\nr = {dist = 'uniform', low = 1, high = nan}\n",
         "random.r: low and high must be finite"),
        ("[scenario]\nsetpoints = [[0.0, nan, 0.0]]\n", r"setpoints\[0\] must be finite"),
    ],
)
def test_bad_specs_are_typed_one_line_errors_before_any_work(tmp_path, capsys, text, match):
    path = _write(tmp_path, text)
    with pytest.raises(StudySpecError, match=match):
        Study.from_toml(path)
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--scheduler", "serial",
                 "--no-progress"]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("mpc-casadi sweep: error:")
    assert not out.exists()  # nothing ran, nothing was written


def test_api_scenarios_are_validated_too():
    from mpc_casadi.studies import Scenario

    with pytest.raises(StudySpecError, match="finite"):
        Scenario(duration=math.nan)
    with pytest.raises(StudySpecError, match="control period"):
        Study(scenario=Scenario(duration=0.01))
