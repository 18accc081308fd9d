import csv
import json

from mpc_casadi.cli import main


def test_nmpc_quick_writes_table_goals_and_figure(tmp_path, capsys):
    assert main(["nmpc", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "goal: NMPC overshoot ≤ 5 %" in out
    data = json.loads((tmp_path / "tank_test.json").read_text())
    rows = {r["controller"]: r for r in data["rows"]}
    assert list(rows) == [
        "linear Np=50 du_weight=1.25",
        "NMPC-RTI Np=50 du_weight=1.25",
        "NMPC-RTI Np=50 du_weight=1.25 grid 0.2 s",
    ]
    assert data["config"]["test"]["duration"] == 40.0
    lin = rows["linear Np=50 du_weight=1.25"]
    coarse = rows["NMPC-RTI Np=50 du_weight=1.25 grid 0.2 s"]
    # The paper's Fig. 2 tuning on the nonlinear plant: the linear MPC overshoots by ≈ 31 %;
    # the NMPC with the same 50 intervals over 10 s stays under 5 % and settles sooner.
    assert 25.0 < lin["overshoot_pct"] < 40.0
    assert coarse["overshoot_pct"] < 5.0
    assert coarse["settling_s"] is not None and coarse["settling_s"] < lin["settling_s"]
    assert all(r["limit_violations"] == 0 for r in rows.values())
    assert all(r["solved_pct"] == 100.0 for r in rows.values() if r["kind"] == "nmpc")
    with (tmp_path / "tank_test.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == 3
    goals = (tmp_path / "tank_test_goals.txt").read_text()
    assert goals.count("[met]") >= 2 and "NMPC-RTI Np=50 du_weight=1.25 grid 0.2 s" in goals
    assert (tmp_path / "tank_test_Np50_r1.25.png").stat().st_size > 20_000
