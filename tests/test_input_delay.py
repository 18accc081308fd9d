"""Input delays as states: the transform, a delayed plant under control, the C round trip."""

from __future__ import annotations

import numpy as np
import pytest

import mpc_casadi as mc
from mpc_casadi.codegen import CompiledController, build_shared, generate
from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.delphin2.c_trace import errors, record, replay
from mpc_casadi.delphin2.presets import PAPER_FIG2, delphin2_controller

_A = np.array([[0, 1, 0, 0], [-2.0, -0.2, 1.0, 0], [0, 0, 0, 1], [1.0, 0, -1.5, -0.1]], dtype=float)
_B = np.array([[0, 0], [1.0, 0], [0, 0], [0, 0.5]])
_C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
PLANT = mc.LinearModel(_A, _B, _C, input_names=("f1", "f2")).discretize(0.1)
LIMITS = mc.InputConstraints(u_min=[-1.0, -1.0], u_max=[1.0, 1.0], du_min=-0.3, du_max=0.3)
SETTINGS = mc.MPCSettings(Np=30, Nc=6, du_weight=0.05, output_weight=[1.0, 2.0])
R = np.array([0.2, 0.1])


def test_zero_delay_is_the_same_model():
    m = mc.with_input_delay(PLANT, 0)
    for key in ("A", "B", "C"):
        np.testing.assert_array_equal(getattr(m, key), getattr(PLANT, key))
    assert m.dt == PLANT.dt and m.state_names == PLANT.state_names
    assert m.input_names == PLANT.input_names and m.output_names == PLANT.output_names


def test_delay_line_shifts_the_input_and_carries_names():
    m = mc.with_input_delay(PLANT, [2, 0])
    assert m.nx == 6 and m.nu == 2 and m.ny == 2
    assert m.state_names[4:] == ("f1_delay1", "f1_delay2")
    # impulse on f1: the plant sees it 2 samples later; f2 acts at once
    rng = np.random.default_rng(0)
    u_seq = rng.normal(size=(12, 2))
    x, xd = np.zeros(4), np.zeros(6)
    for k in range(12):
        u_late = np.array([u_seq[k - 2, 0] if k >= 2 else 0.0, u_seq[k, 1]])
        np.testing.assert_allclose(m.C @ xd, PLANT.C @ x, atol=1e-14)
        x = PLANT.A @ x + PLANT.B @ u_late
        xd = m.A @ xd + m.B @ u_seq[k]


@pytest.mark.parametrize("bad", [-1, 1.5, [1, 2, 3], True])
def test_bad_delays_are_typed_errors(bad):
    with pytest.raises((ValidationError, DimensionError)):
        mc.with_input_delay(PLANT, bad)


def test_continuous_model_is_refused():
    with pytest.raises(ValidationError, match="discrete"):
        mc.with_input_delay(mc.LinearModel(_A, _B, _C), 1)


def _overshoot(model_for_controller, true_plant, steps=150):
    c = mc.MPCController(model_for_controller, SETTINGS, LIMITS)
    x = np.zeros(true_plant.nx)
    ys = []
    for _ in range(steps):
        y = true_plant.C @ x
        u = c.make_step(y, R)
        x = true_plant.A @ x + true_plant.B @ u
        ys.append(y)
    ys = np.array(ys)
    assert c.counters.qp == steps
    return float(np.max((ys[:, 0] - R[0]) / R[0])), ys


def test_delay_aware_controller_overshoots_less():
    delayed = mc.with_input_delay(PLANT, 4)
    aware, y_aware = _overshoot(delayed, delayed)
    naive, _ = _overshoot(PLANT, delayed)
    assert aware < 0.5 * naive, (aware, naive)
    np.testing.assert_allclose(y_aware[-1], R, atol=1e-3)


@pytest.mark.parametrize("precision,tol", [("double", 1e-12), ("float", 1e-4)])
def test_delayed_model_in_generated_c(tmp_path, precision, tol):
    base = delphin2_controller(PAPER_FIG2)
    ctrl = mc.MPCController(
        mc.with_input_delay(base.plant, 1),
        base.settings,
        base.constraints,
        backend="hildreth",
        backend_settings=base.backend.settings,
        fallback=base.fallback,
        u0=base.initial_input,
    )
    tr = record(ctrl, 200)
    res = generate(ctrl, tmp_path / precision, precision=precision)
    assert res.dims["nx"] == base.formulation.augmented.nx + 2
    abs_err, rel_err = errors(replay(CompiledController(res, build_shared(res)), tr)["u"], tr.u)
    assert (abs_err if precision == "double" else rel_err) <= tol, (abs_err, rel_err)
