import json

from mpc_casadi.cli import main


def test_reproduce_quick_writes_table_and_figures(tmp_path, capsys):
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "overshoot_pct" in out
    assert "Np =  25: stable 0/2 (none)" in out
    assert "Np =  50: stable 1/2 (du_weight ∈ [1.25, 1.25])" in out
    data = json.loads((tmp_path / "results.json").read_text())
    rows = data["rows"]
    assert len(rows) == 4
    by = {(r["Np"], r["du_weight"]): r for r in rows}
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


def test_codegen_command_generates_builds_and_runs(tmp_path, capsys):
    import shutil

    if shutil.which("make") is None or shutil.which("gcc") is None:
        import pytest

        pytest.skip("needs make and gcc")
    out = tmp_path / "bundle"
    assert main(["codegen", "--out", str(out), "--build", "--prefix", "auv"]) == 0
    text = capsys.readouterr().out
    assert "built and ran" in text
    steps = [line for line in text.splitlines() if line.startswith("step ")]
    assert len(steps) >= 5 and all(" rc 0 " in line for line in steps)
    for name in ("auv.h", "auv_data.c", "auv_dims.h", "Makefile", "CMakeLists.txt", "main.c"):
        assert (out / name).exists(), name
