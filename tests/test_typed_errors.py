"""Issue 18 item 7: bad input paths give typed errors naming the value, never a bare one."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_casadi.cli import main
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.core.validation import as_matrix, as_vector, positive_float, to_float_array
from mpc_casadi.qp.problem import QPProblem
from mpc_casadi.qp.solvers import available_backends, solve_qp


class _BadFloat:
    def __float__(self):
        raise ArithmeticError("no value")

    def __repr__(self):
        return "BadFloat()"


class _BadRepr(_BadFloat):
    def __repr__(self):
        raise RuntimeError("no repr either")


@pytest.mark.parametrize(
    "convert",
    [
        lambda v: as_vector([1.0, v], "y", 2),
        lambda v: as_matrix([[1.0, v]], "P"),
        lambda v: to_float_array(np.array([v, 1.0], dtype=object), "r"),
        lambda v: positive_float(v, "dt"),
    ],
)
def test_an_element_whose_float_raises_is_a_validation_error(convert):
    with pytest.raises(ValidationError, match="ArithmeticError") as err:
        convert(_BadFloat())
    assert "BadFloat()" in str(err.value)  # the message names the value
    with pytest.raises(ValidationError):
        convert(_BadRepr())  # even when the value cannot be printed


def test_complex_scalars_are_refused_by_positive_float():
    with pytest.raises(ValidationError, match="real"):
        positive_float(1 + 0j, "dt")
    with pytest.raises(ValidationError, match="complex"):
        as_vector(np.array([1.0, 2.0], dtype=object) + 1j, "y", 2)


@pytest.mark.parametrize("backend", available_backends())
def test_zero_row_blocks_are_solved_by_every_backend(backend):
    # quadprog answered NUMERICAL_ERROR ("Out of bounds on buffer access") on this valid QP
    p = QPProblem(np.eye(2), np.array([1.0, -1.0]), np.zeros((0, 2)), np.zeros(0),
                  np.zeros((0, 2)), np.zeros(0))
    sol = solve_qp(p, backend)
    assert sol.status in (SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE), sol.native_status
    np.testing.assert_allclose(sol.x, [-1.0, 1.0], atol=1e-4)


@pytest.mark.parametrize(
    "argv",
    [
        ["reproduce", "--depth-offset", "nan"],
        ["reproduce", "--depth-offset", "inf"],
        ["reproduce", "--depth-offset=-inf"],
        ["reproduce", "--depth-offset", "1e400"],
        ["codegen", "--osqp-rho", "0"],
        ["codegen", "--osqp-rho", "nan"],
        ["codegen", "--osqp-max-iter", "0"],
        ["codegen", "--osqp-eps-abs", "-1"],
        ["codegen", "--osqp-eps-rel", "inf"],
        ["sweep", "study.toml", "--workers", "0"],
    ],
)
def test_cli_refuses_non_finite_and_out_of_range_numbers(argv, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--out", str(tmp_path / "out")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "must be" in err
    assert not (tmp_path / "out").exists()  # refused before any work


def test_run_closed_loop_refuses_a_period_mismatch():
    from mpc_casadi.delphin2.presets import PAPER_FIG2, delphin2_controller, tank_simulator
    from mpc_casadi.sim.closed_loop import controller_period, run_closed_loop

    ctrl = delphin2_controller(PAPER_FIG2)
    sim = tank_simulator(seed=1, u0=ctrl.u)
    assert controller_period(ctrl) == pytest.approx(sim.dt)
    sim.dt = 2 * sim.dt
    with pytest.raises(ValidationError, match="period"):
        run_closed_loop(ctrl, sim, [1.0, 0.0], 5)


def test_run_closed_loop_refuses_an_nmpc_with_another_period():
    # the case: an NMPC with dt = 0.2 on the 0.1 s tank simulator overshot 82 %
    from mpc_casadi.delphin2 import ONBOARD_LIMITS, delphin2_model, tank_simulator
    from mpc_casadi.nmpc import NMPCController, NMPCSettings
    from mpc_casadi.sim.closed_loop import controller_period, run_closed_loop

    settings = NMPCSettings(Np=10, dt=0.2, Nc=3, output_weight=[20.0, 50.0], du_weight=1.0)
    ctrl = NMPCController(delphin2_model(), settings, ONBOARD_LIMITS,
                          x0=[0.0, 0.0, 0.0, 0.0, 0.7, 0.7], u0=[0.7, 0.7])
    assert controller_period(ctrl) == pytest.approx(0.2)
    sim = tank_simulator(seed=1)
    assert sim.dt == pytest.approx(0.1)
    with pytest.raises(ValidationError, match=r"0\.2 s but the simulator's dt is 0\.1 s"):
        run_closed_loop(ctrl, sim, [1.0, 0.0], 5)
