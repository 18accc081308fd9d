"""What a new user meets first: trim start, quiet solvers, typed errors on strings, short runs."""

from __future__ import annotations

import re

import casadi as ca
import numpy as np
import pytest

from mpc_casadi import Model
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.sim.closed_loop import run_closed_loop
from mpc_casadi.sim.simulator import Simulator


def pendulum() -> Model:
    """A damped pendulum driven by a torque: ẍ = −2 sin x − 0.3 ẋ + u."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 0.3 * x[1] + u[0])
    return Model(x, u, rhs, x[0:1], name="pendulum")


# -- 1. from_casadi starts from the trim input --------------------------------------------------


@pytest.mark.parametrize("backend", ["hildreth", "osqp"])
def test_pendulum_held_at_trim_stays_there(backend):
    theta = 0.3
    x_op, u_op = np.array([theta, 0.0]), np.array([2.0 * np.sin(theta)])
    model = pendulum()
    ctrl = MPCController.from_casadi(
        model, x_op, u_op, 0.05,
        MPCSettings(Np=40, Nc=4, du_weight=0.1),
        InputConstraints(-1.5, 1.5, -0.2, 0.2),
        backend=backend,
    )
    np.testing.assert_allclose(ctrl.initial_input, u_op)
    res = run_closed_loop(ctrl, Simulator(model, 0.05, x_op, substeps=5), [theta], 200)
    assert np.max(np.abs(res.y_true[:, 0] - theta)) < 1e-6
    np.testing.assert_allclose(res.u[:, 0], u_op[0], atol=1e-6)


def test_trim_input_is_clipped_into_the_bounds_and_u0_still_wins():
    model = pendulum()
    settings = MPCSettings(Np=10, Nc=2)
    ctrl = MPCController.from_casadi(
        model, [0.3, 0.0], [2.0 * np.sin(0.3)], 0.05, settings, InputConstraints(-0.5, 0.5)
    )
    np.testing.assert_array_equal(ctrl.initial_input, [0.5])
    ctrl = MPCController.from_casadi(
        model, [0.3, 0.0], [0.59], 0.05, settings, InputConstraints(-1, 1), u0=[0.1]
    )
    np.testing.assert_array_equal(ctrl.initial_input, [0.1])
    ctrl = MPCController.from_casadi(model, [0.0, 0.0], [0.2], 0.05, settings)
    np.testing.assert_array_equal(ctrl.initial_input, [0.2])


# -- 7. text is not a number ------------------------------------------------------------------

TEXT_VALUES = [
    "0.5",
    b"0.5",
    np.array(["0.5"]),
    np.array(["0.5", 1.0], dtype=object),
    ["0.5", 1.0],
    [b"0.5"],
]


@pytest.mark.parametrize("value", TEXT_VALUES, ids=repr)
def test_text_is_rejected_by_make_step(value):
    from mpc_casadi.core.errors import ValidationError

    ctrl = MPCController.from_casadi(pendulum(), [0, 0], [0], 0.05, MPCSettings(Np=10, Nc=2))
    with pytest.raises(ValidationError, match="y must be numeric, got") as err:
        ctrl.make_step(y=value, r=[0.0])
    assert "0.5" in str(err.value)  # the bad value is named
    with pytest.raises(ValidationError, match="r must be numeric"):
        ctrl.make_step(y=[0.0], r=value)
    assert ctrl.counters.qp == 0  # nothing was solved on a string


@pytest.mark.parametrize("value", TEXT_VALUES, ids=repr)
def test_text_is_rejected_by_qp_problem_and_linear_model(value):
    from mpc_casadi.core.errors import ValidationError
    from mpc_casadi.core.linear_model import LinearModel
    from mpc_casadi.qp.problem import QPProblem

    with pytest.raises(ValidationError, match="q must be numeric"):
        QPProblem(np.eye(np.size(value)), value)
    with pytest.raises(ValidationError, match="P must be numeric"):
        QPProblem(value, np.zeros(np.size(value)))
    with pytest.raises(ValidationError, match="A must be numeric"):
        LinearModel([value], np.ones((1, 1)), np.ones((1, 1)), 0.1)
    with pytest.raises(ValidationError, match="B must be numeric"):
        LinearModel(np.eye(1), value, np.ones((1, 1)), 0.1)


def test_numbers_still_convert():
    from mpc_casadi.core.validation import to_float_array

    np.testing.assert_array_equal(to_float_array([1, 2.5], "v"), [1.0, 2.5])
    np.testing.assert_array_equal(to_float_array(np.array([1.0], dtype=object), "v"), [1.0])
    np.testing.assert_array_equal(to_float_array(ca.DM([1, 2]), "v"), [[1.0], [2.0]])
    assert to_float_array(np.float32(2), "v") == 2.0


# -- 8. qpsolvers:daqp names an infeasible QP ---------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        {"G": np.array([[1.0, 0.0], [-1.0, 0.0]]), "h": np.array([-1.0, -1.0])},  # x1 ≤ −1, x1 ≥ 1
        {  # an equality outside the box, with a redundant inequality
            "G": np.array([[1.0, 0.0]]), "h": np.array([5.0]),
            "A": np.array([[1.0, 1.0]]), "b": np.array([3.0]),
            "lb": -np.ones(2), "ub": np.ones(2),
        },
    ],
    ids=["inequalities", "equality_and_box"],
)
def test_qpsolvers_daqp_reports_primal_infeasible(kw):
    from mpc_casadi.core.status import SolverStatus
    from mpc_casadi.qp.problem import QPProblem
    from mpc_casadi.qp.solvers import available_backends, solve_qp

    if "qpsolvers:daqp" not in available_backends():
        pytest.skip("qpsolvers:daqp not installed")
    sol = solve_qp(QPProblem(np.eye(2), np.ones(2), **kw), "qpsolvers:daqp")
    assert sol.status is SolverStatus.PRIMAL_INFEASIBLE
    assert sol.native_status == "exitflag -1"
    feasible = solve_qp(QPProblem(np.eye(2), np.ones(2), lb=-np.ones(2)), "qpsolvers:daqp")
    assert feasible.status is SolverStatus.SOLVED


# -- 2./3. the command line ----------------------------------------------------------------------


def _cli(*args, env=None, timeout=300):
    import os
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-m", "mpc_casadi.cli", *args],
        capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})},
    )


def test_cli_version_and_usage_errors_are_one_line():
    from mpc_casadi import __version__

    proc = _cli("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"mpc-casadi {__version__}"
    usage_errors = (["compare", "--nope"], ["codegen", "--variant", "cuda"], ["reproduce", "-q"])
    for args in usage_errors:
        proc = _cli(*args)
        assert proc.returncode == 2, args
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr, args


def test_cli_unknown_backend_is_an_error_listing_the_available_ones(tmp_path):
    from mpc_casadi.qp.solvers import available_backends

    proc = _cli("compare", "--backends", "hildreth,nosuch", "--out", str(tmp_path / "c"))
    assert proc.returncode == 2
    line = proc.stderr.strip()
    assert len(line.splitlines()) == 1 and "'nosuch'" in line
    assert all(name in line for name in available_backends())
    assert not (tmp_path / "c").exists()  # nothing ran, nothing written


def test_cli_unwritable_out_fails_before_any_simulation(tmp_path, capsys):
    import os
    import time

    from mpc_casadi.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for cmd in (["reproduce", "--no-progress"], ["compare", "--quick"], ["codegen"]):
        t0 = time.perf_counter()
        assert main([*cmd, "--out", str(blocker / "out")]) == 2
        assert time.perf_counter() - t0 < 5.0  # the full study takes minutes
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "not a writable folder" in err, err
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        assert main(["reproduce", "--out", str(ro), "--no-progress"]) == 2


def test_cli_runtime_errors_are_one_line_without_traceback(tmp_path):
    (tmp_path / "broken_factory.py").write_text(
        "from mpc_casadi import MPCController, LinearModel, MPCSettings\n"
        "def make():\n"
        "    plant = LinearModel([[1.0]], [[1.0]], [[1.0]], 0.1)\n"
        "    return MPCController(plant, MPCSettings(Np=5, Nc=2), backend='osqp')\n"
    )
    # the Hildreth variant needs backend='hildreth': a CodegenError, reported in one line
    proc = _cli("codegen", "--controller", "broken_factory:make", "--out", str(tmp_path / "b"),
                env={"PYTHONPATH": str(tmp_path)})
    assert proc.returncode == 1
    assert proc.stderr.startswith("mpc-casadi codegen: error: CodegenError: variant 'hildreth'")
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_every_cli_option_has_help():
    import argparse

    from mpc_casadi.cli import build_parser

    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(subs.choices) >= {"reproduce", "compare", "codegen"}
    for name, sub in [("", parser), *subs.choices.items()]:
        for action in sub._actions:
            if isinstance(action, argparse._SubParsersAction):
                continue
            assert action.help and action.help.strip(), (name, action.option_strings)


def test_readme_commands_table_shows_the_real_defaults():
    import re
    from pathlib import Path

    from mpc_casadi.cli import build_parser

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    rows = {m.group(1): m.group(0) for m in re.finditer(r"^\| `mpc-casadi (\w+).*$", text, re.M)}
    parser = build_parser()
    for cmd, default_out in (
        ("reproduce", "results/paper_reproduction"),
        ("compare", "results/compare"),
        ("codegen", "results/codegen"),
    ):
        args = parser.parse_args([cmd])
        assert str(args.out) == default_out
        assert "[--out DIR]" in rows[cmd] and f"`--out {default_out}`" in rows[cmd], cmd
    assert "--controller MODULE:FUNCTION" in rows["codegen"]
    args = parser.parse_args(["codegen"])
    assert (args.precision, args.variant) == ("double", "hildreth")


FACTORY = '''
import re

import casadi as ca
from mpc_casadi import InputConstraints, Model, MPCController, MPCSettings


def make_controller():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    rhs = ca.vertcat(x[1], -2.0 * ca.sin(x[0]) - 0.3 * x[1] + u[0])
    model = Model(x, u, rhs, x[0:1], name="pendulum")
    return MPCController.from_casadi(
        model, [0.3, 0.0], [2.0 * 0.29552020666133955], 0.05,
        MPCSettings(Np=30, Nc=3, du_weight=0.1), InputConstraints(-1.5, 1.5, -0.2, 0.2),
    )


not_a_function = 3
'''


def test_codegen_of_the_users_own_controller(tmp_path, monkeypatch, capsys):
    import shutil

    from mpc_casadi.cli import main

    pkg = tmp_path / "userpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "tuning.py").write_text(FACTORY)
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "bundle"
    build = shutil.which("make") is not None and shutil.which("gcc") is not None
    args = ["codegen", "--controller", "userpkg.tuning:make_controller", "--out", str(out),
            "--prefix", "pend"]
    assert main(args + (["--build"] if build else [])) == 0
    text = capsys.readouterr().out
    assert "userpkg.tuning:make_controller" in text and "nx=3, ny=1, nu=1" in text
    assert (out / "pend.h").exists() and (out / "pend_data.c").exists()
    if build:
        steps = [line for line in text.splitlines() if line.startswith("step ")]
        assert steps and all(" rc 0 " in line for line in steps)
    # the same factory through the OSQP variant, with its settings from the command line
    assert main(["codegen", "--controller", "userpkg.tuning:make_controller", "--variant", "osqp",
                 "--osqp-rho", "0.2", "--osqp-max-iter", "500", "--out", str(tmp_path / "o")]) == 0
    assert "osqp: rho=0.2, max_iter=500" in capsys.readouterr().out


@pytest.mark.parametrize(
    "spec, message",
    [
        ("userpkg.tuning", "must look like package.module:function"),
        ("userpkg.tuning:", "must look like package.module:function"),
        ("userpkg/tuning:make_controller", "must look like package.module:function"),
        ("userpkg.nosuch:make_controller", "cannot import 'userpkg.nosuch'"),
        ("userpkg.tuning:nosuch", "has no 'nosuch'"),
        ("userpkg.tuning:not_a_function", "is not callable"),
        ("userpkg.tuning:ca", "is not callable"),
    ],
)
def test_wrong_controller_spec_is_a_typed_one_line_error(tmp_path, monkeypatch, capsys, spec,
                                                         message):
    from mpc_casadi.cli import UsageError, load_controller, main
    from mpc_casadi.core.errors import ValidationError

    pkg = tmp_path / "userpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "tuning.py").write_text(FACTORY)
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(UsageError, match=re.escape(message)):
        load_controller(spec)
    assert issubclass(UsageError, ValidationError)
    assert main(["codegen", "--controller", spec, "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "b").exists()


# -- 4. quiet by default ---------------------------------------------------------------------------

QUIET_BACKENDS = ["osqp", "qpsolvers:osqp", "casadi:osqp", "casadi:qpoases", "qpsolvers:qpoases"]

QUIET_SCRIPT = '''
import dataclasses
import sys
import numpy as np
from mpc_casadi.sim.closed_loop import run_closed_loop
from mpc_casadi.delphin2.presets import PAPER_FIG2, delphin2_controller, tank_simulator
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import make_backend

P = np.array([[4.0, 1.0], [1.0, 2.0]])
box = dict(G=np.array([[1.0, 1.0]]), h=np.array([1.0]), lb=-np.ones(2), ub=np.ones(2))
for name in sys.argv[1:]:
    for q in ([1.0, 1.0], [-10.0, -10.0]):  # optimum inside the box, then on its corner
        sol = make_backend(name, QPProblem(P, np.array(q), **box)).solve()
        assert sol.status.has_iterate, (name, sol.status)  # qpsolvers:osqp: loose defaults
    ctrl = delphin2_controller(dataclasses.replace(PAPER_FIG2, backend=name))
    res = run_closed_loop(ctrl, tank_simulator(seed=1, u0=ctrl.u), [1.0, 0.0], 100)
    sys.stderr.write(f"{name}: {res.sources.count('qp')} qp steps\\n")
'''


def test_solvers_print_nothing_on_stdout():
    import subprocess
    import sys

    from mpc_casadi.qp.solvers import available_backends

    names = [b for b in QUIET_BACKENDS if b in available_backends()]
    assert "osqp" in names
    proc = subprocess.run(
        [sys.executable, "-c", QUIET_SCRIPT, *names], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    assert all(f"{name}: 100 qp steps" in proc.stderr for name in names), proc.stderr


def test_osqp_still_polishes_when_a_constraint_is_active():
    from mpc_casadi.qp.problem import QPProblem
    from mpc_casadi.qp.solvers import solve_qp

    P = np.array([[4.0, 1.0], [1.0, 2.0]])
    box = dict(G=np.array([[1.0, 1.0]]), h=np.array([1.0]), lb=-np.ones(2), ub=np.ones(2))
    active = solve_qp(QPProblem(P, np.array([-10.0, -10.0]), **box), "osqp")
    assert active.info["status_polish"] == 1  # polished: the exact active-set answer
    np.testing.assert_allclose(active.x, [0.25, 0.75], atol=1e-12)  # on x1 + x2 = 1
    inactive = solve_qp(QPProblem(P, np.array([1.0, 1.0]), **box), "osqp")
    assert inactive.info["status_polish"] == 0  # nothing to polish, nothing printed
    np.testing.assert_allclose(inactive.x, np.linalg.solve(P, [-1.0, -1.0]), atol=1e-6)


def test_cli_unexpected_errors_are_one_line_too(monkeypatch, capsys):
    import mpc_casadi.cli as cli

    def boom(args):
        raise KeyError("x_hat")

    monkeypatch.setattr(cli, "_reproduce", boom)
    assert cli.main(["reproduce"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "mpc-casadi reproduce: error: KeyError: 'x_hat'" + cli.TRACEBACK_HINT
    monkeypatch.setenv("MPC_CASADI_TRACEBACK", "1")
    with pytest.raises(KeyError):
        cli.main(["reproduce"])
