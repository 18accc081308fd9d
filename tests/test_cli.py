import json

from mpc_casadi.cli import main


def test_reproduce_quick_writes_table_and_figures(tmp_path, capsys):
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "overshoot_pct" in out
    data = json.loads((tmp_path / "results.json").read_text())
    rows = data["rows"]
    assert len(rows) == 4
    by = {(r["Np"], r["r"]): r for r in rows}
    assert not by[(25, 1.25)]["stable"]  # the paper: Np = 25 never stable
    assert by[(50, 1.25)]["stable"]
    assert all(r["limit_violations"] == 0 for r in rows)
    assert len((tmp_path / "results.csv").read_text().splitlines()) == 5  # header + 4 runs
    for name in (
        "fig2_step_response.png",
        "fig3_overshoot.png",
        "fig4_settling.png",
        "fig5_final_pitch.png",
    ):
        assert (tmp_path / name).stat().st_size > 10_000


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "reproduce" in capsys.readouterr().out
