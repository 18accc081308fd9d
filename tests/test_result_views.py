"""Results a user looks at: summary repr, .plot() with labelled axes and limits, .to_frame()."""

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

import mpc_casadi as mc
from mpc_casadi.qp.crossval import CROSSVAL_COLUMNS, BackendSpec, run_crossval
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.sim.loop_compare import (
    COMPARE_COLUMNS,
    LoopCompareRow,
    compare_closed_loop,
    compare_legend,
)

PLANT = mc.LinearModel(
    np.array([[0.0, 1.0], [-2.0, -0.5]]),
    np.array([[0.0], [1.0]]),
    np.array([[1.0, 0.0]]),
    output_names=("position",),
    input_names=("force",),
).discretize(0.1)
LIMITS = mc.InputConstraints(u_min=-3.0, u_max=3.0, du_min=-0.3, du_max=0.3)


def _controller(backend="hildreth"):
    return mc.MPCController(PLANT, mc.MPCSettings(Np=30, Nc=5, du_weight=0.05), LIMITS,
                            backend=backend)


@pytest.fixture(scope="module")
def run():
    return mc.run_closed_loop(_controller(), mc.Simulator(PLANT, 0.1, np.zeros(2)), [1.0], 60)


@pytest.fixture(scope="module")
def pendulum_run():
    import casadi as ca

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], (u[0] - 0.2 * 9.81 * 0.5 * ca.sin(x[0]) - 0.05 * x[1]) / 0.05)
    model = mc.Model(x, u, rhs, y=x[0], state_names=("angle", "rate"), input_names=("torque",),
                     output_names=("angle",), state_units=("rad", "rad/s"),
                     input_units=("N m",), output_units=("rad",))
    x_op, u_op = model.trim([0.5, 0.0], [0.0])
    ctrl = mc.MPCController.from_casadi(
        model, x_op, u_op, dt=0.05, settings=mc.MPCSettings(Np=30, Nc=4, du_weight=0.5),
        constraints=mc.InputConstraints(u_min=0.0, u_max=1.5, du_min=-0.1, du_max=0.1), u0=u_op,
    )
    return mc.run_closed_loop(ctrl, mc.Simulator(model, 0.05, x0=x_op), [0.6], 40)


def test_closed_loop_repr_is_a_short_summary(run):
    text = repr(run)
    lines = text.splitlines()
    assert 3 <= len(lines) <= 8
    assert lines[0].startswith("ClosedLoopResult: 60 steps of 0.1 s")
    assert "position" in text and "force" in text and "limit violations 0" in text
    assert "array" not in text and "[[" not in text


def test_closed_loop_frame_has_one_row_per_step(run):
    df = run.to_frame()
    assert list(df.columns) == [
        "t", "y_true_position", "y_meas_position", "r_position", "u_force", "du_force",
        "du_solver_force", "x_x0", "x_x1", "iterations", "status", "source", "step_time_s",
        "solve_time_s",
    ]
    assert df.shape == (60, 14)
    np.testing.assert_array_equal(df["t"], run.t)
    np.testing.assert_array_equal(df["u_force"], run.u[:, 0])
    np.testing.assert_array_equal(df["x_x1"], run.x_plant[:, 1])
    assert set(df["source"]) == {"qp"}


def test_closed_loop_plot_labels_axes_units_and_limits(pendulum_run, tmp_path):
    fig = pendulum_run.plot(title="pendulum")
    path = tmp_path / "cl.png"
    fig.savefig(path)
    assert path.stat().st_size > 10_000
    axes = fig.axes
    assert [a.get_ylabel() for a in axes] == [
        "angle [rad]", "input [N m]", "Δinput per step [N m]", "solver iterations [-]",
    ]
    assert axes[-1].get_xlabel() == "time [s]"
    legend = [t.get_text() for t in axes[1].get_legend().get_texts()]
    assert "input limits (min, max)" in legend and "torque [N m]" in legend
    assert "set-point" in [t.get_text() for t in axes[0].get_legend().get_texts()]
    # the limits are drawn and inside the frame
    lo, hi = axes[1].get_ylim()
    assert lo < 0.0 and hi > 1.5
    lo, hi = axes[2].get_ylim()
    assert lo < -0.1 and hi > 0.1
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_closed_loop_units_come_from_the_model(pendulum_run):
    assert pendulum_run.output_units == ("rad",) and pendulum_run.input_names == ("torque",)
    assert "rad" in repr(pendulum_run)
    assert "y_true_angle" in pendulum_run.to_frame().columns


@pytest.fixture(scope="module")
def comparison():
    from mpc_casadi.delphin2.scenarios import constrained_dive

    scenario = constrained_dive(duration=4.0, buoyancy_change_at=2.0)
    specs = [BackendSpec("hildreth", "hildreth", HildrethSettings()), BackendSpec("osqp", "osqp"),
             BackendSpec("broken", "hildreth", "not a settings object")]
    return compare_closed_loop(scenario, specs, reference="qpsolvers:quadprog")


def test_loop_compare_repr_frame_and_plot(comparison, tmp_path):
    text = repr(comparison)
    assert text.startswith("LoopCompareResult: scenario") and "reference qpsolvers:quadprog" in text
    assert "failed: broken" in text and len(text.splitlines()) <= 8
    df = comparison.to_frame()
    assert list(df["backend"]) == ["hildreth", "osqp", "broken"]
    assert list(df.columns) == [f.name for f in LoopCompareRow.__dataclass_fields__.values()]
    assert df.loc[0, "replay_agree"] == df.loc[0, "replay_steps"] == 40
    assert df.loc[2, "error"] and np.isnan(df.loc[2, "replay_max_x_error"])
    fig = comparison.plot()
    fig.savefig(tmp_path / "cmp.png")
    a0, a1, a2 = fig.axes
    assert "x_ref" in a0.get_xlabel() and "µs" in a1.get_xlabel()
    assert a2.get_xlabel() == "time [s]" and a2.get_ylabel() == "Z [m]"
    assert any("agreement tolerance" in t.get_text() for t in a0.get_legend().get_texts())
    labels = [t.get_text() for t in a2.get_legend().get_texts()]
    assert "set-point" in labels and "qpsolvers:quadprog (reference)" in labels


def test_every_compare_column_is_explained(comparison):
    head = comparison.table().splitlines()[1]
    for name in COMPARE_COLUMNS:
        assert name in head, name
        assert name in compare_legend()
    from pathlib import Path

    docs = (Path(__file__).resolve().parents[1] / "docs" / "tutorials" /
            "comparing_backends.md").read_text()
    for name in COMPARE_COLUMNS:
        assert f"`{name}`" in docs, name


def test_crossval_repr_frame_and_plot(tmp_path):
    ctrl = _controller()
    x, problems = np.zeros(2), []
    for _ in range(6):
        u_prev = ctrl.u.copy()
        u = ctrl.make_step(PLANT.C @ x, r=[1.0])
        problems.append(ctrl.formulation.problem(ctrl.log[-1].x_hat, np.array([1.0]), u_prev))
        x = PLANT.A @ x + PLANT.B @ u
    res = run_crossval(problems, ["hildreth", "osqp"], reference="qpsolvers:quadprog")
    text = repr(res)
    assert text.startswith("CrossvalResult: 2 backends × 6 problems")
    assert "agree with qpsolvers:quadprog on every problem: 2/2" in text
    df = res.to_frame()
    assert list(df["backend"]) == ["hildreth", "osqp"]
    for col in ("n_problems", "success_0.001", "success_1e-06", "success_1e-09", "agree",
                "worst_violation", "max_x_error", "median_iterations", "median_time_s",
                "p95_time_s", "max_time_s", "statuses"):
        assert col in df.columns, col
    assert (df["n_problems"] == 6).all() and (df["agree"] == 6).all()
    rows = res.rows_frame()
    assert rows.shape[0] == 12 and {"problem", "x_error", "success_1e-06"} <= set(rows.columns)
    fig = res.plot()
    fig.savefig(tmp_path / "cv.png")
    a0, a1, a2 = fig.axes
    assert "fraction" in a0.get_xlabel() and "x_ref" in a1.get_xlabel()
    assert a2.get_xlabel() == "solve time per problem [ms]"
    assert [t.get_text() for t in a0.get_legend().get_texts()] == [
        "tol 0.001", "tol 1e-06", "tol 1e-09"]
    assert any("agreement tolerance" in t.get_text() for t in a1.get_legend().get_texts())
    head = res.table().splitlines()[0]
    for name in ("agree", "worst viol", "max xerr", "iters", "med ms", "p95 ms", "max ms"):
        assert name in head and name.split(" / ")[0] in " ".join(CROSSVAL_COLUMNS)


def test_compare_help_explains_every_column(capsys):
    from mpc_casadi.cli import main

    with pytest.raises(SystemExit):
        main(["compare", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "columns of the table:" in text
    for name, meaning in COMPARE_COLUMNS.items():
        assert name in text and " ".join(meaning.split())[:30] in text, name
