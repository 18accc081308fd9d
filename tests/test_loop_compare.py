import json

import numpy as np

from mpc_casadi.cli import main
from mpc_casadi.delphin2.scenarios import constrained_dive
from mpc_casadi.qp.crossval import BackendSpec
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.sim.loop_compare import compare_closed_loop


def test_closed_loop_comparison_scores_backends_on_identical_qps():
    scenario = constrained_dive(duration=8.0, buoyancy_change_at=4.0)
    specs = [
        BackendSpec("hildreth", "hildreth", HildrethSettings()),
        BackendSpec("hildreth[paper]", "hildreth", HildrethSettings.paper()),
        BackendSpec("osqp", "osqp"),
        BackendSpec("broken", "hildreth", "not a settings object"),
    ]
    result = compare_closed_loop(scenario, specs, reference="qpsolvers:quadprog")
    rows = {r.backend: r for r in result.rows}
    assert set(rows) == {"hildreth", "hildreth[paper]", "osqp", "broken"}
    assert "ValidationError" in rows["broken"].error  # reported, not dropped
    h = rows["hildreth"]
    assert h.replay_steps == 80 and h.replay_agree == 80
    assert h.replay_max_x_error < 1e-8 and h.loop_max_du_diff < 1e-8
    assert h.max_iterations > 0, "the scenario must activate constraints"
    paper = rows["hildreth[paper]"]
    assert paper.replay_max_x_error > h.replay_max_x_error  # the paper's early stop shows
    for r in (h, paper, rows["osqp"]):
        assert r.loop_limit_violations == 0
        assert np.isfinite(r.solve_median_us)
    assert "hildreth" in result.table()


def test_compare_command_quick_writes_outputs(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert (
        main(
            [
                "compare",
                "--quick",
                "--backends",
                "hildreth,proxqp",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "reference: qpsolvers:quadprog" in text
    assert "columns:" in text and "closed-loop steps whose input did not come" in text  # legend
    data = json.loads((out / "compare.json").read_text())
    assert [r["backend"] for r in data["rows"]] == ["hildreth", "proxqp"]
    assert set(data["step_time_vs_np_s"]) == {"hildreth", "proxqp"}
    for name in ("compare.csv", "solve_time_distribution.png", "step_time_vs_np.png"):
        assert (out / name).stat().st_size > 0
