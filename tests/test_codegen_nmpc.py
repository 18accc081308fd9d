"""The NMPC RTI step in generated C against the Python RTI (closed loops, fallbacks, refusals)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from mpc_casadi.codegen import compile_nmpc
from mpc_casadi.core.errors import CodegenError
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS, tank_simulator
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.shell.fallback import FallbackSettings

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")

X0, U0 = [0, 0, 0, 0, 0.7, 0.7], [0.7, 0.7]
NO_GATE = FallbackSettings(max_innovation=np.inf)


def _nmpc(backend: str = "daqp", fallback: FallbackSettings = NO_GATE, **kw) -> NMPCController:
    opts = {"Np": 50, "dt": 0.1, "Nc": 8, "output_weight": [20.0, 50.0], "solver": "rti"}
    s = NMPCSettings(**{**opts, **kw.pop("settings", {})})
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend=backend, x0=X0, u0=U0,
                          fallback=fallback, **kw)


def _loops(py: NMPCController, cc, steps: int, y_fault=None) -> tuple[float, np.ndarray]:
    """Both controllers on their own tank simulator (same noise); worst |u_py − u_c|."""
    sp, sc = tank_simulator(), tank_simulator()
    yp, yc = sp.measure(), sc.measure()
    r = np.array([1.0, 0.0])
    worst, us = 0.0, []
    for k in range(steps):
        if y_fault is not None and k in y_fault:
            yp = yc = np.full(2, np.nan)
        up, uc = py.make_step(yp, r), cc.make_step(yc, r)
        worst = max(worst, float(np.max(np.abs(up - uc))))
        us.append(uc)
        yp, yc = sp.make_step(up), sc.make_step(uc)
    return worst, np.array(us)


@pytest.fixture(scope="module")
def pair():
    return _nmpc(), compile_nmpc(_nmpc(), opt="-O1")


def test_closed_loop_agrees_with_python_rti(pair):
    py, cc = pair
    worst, us = _loops(py, cc, 120, y_fault={40, 41, 90})
    assert worst <= 1e-9
    assert cc.counters.qp == 120 and py.counters.qp == 120
    assert np.all(us >= 0.7 - 1e-12) and np.all(us <= 10.0 + 1e-12)
    assert np.all(np.abs(np.diff(us, axis=0)) <= 2.0 + 1e-12)
    z, _, _ = cc.state()
    assert np.max(np.abs(z - py.estimator.z_hat)) <= 1e-9
    assert abs(us[-1].sum() - py.u.sum()) <= 1e-9


def test_fallback_ladder_agrees_with_python():
    fb = FallbackSettings(max_innovation=np.inf, accept=())  # no answer is ever accepted
    py, cc = _nmpc(fallback=fb), compile_nmpc(_nmpc(fallback=fb), opt="-O1")
    worst, _ = _loops(py, cc, 12)
    assert worst <= 1e-12
    assert cc.counters.hold == 12 and py.counters.hold == 12


def test_qpsolvers_daqp_backend_agrees():
    py = _nmpc(backend="qpsolvers:daqp")
    worst, _ = _loops(py, compile_nmpc(_nmpc(backend="qpsolvers:daqp"), opt="-O1"), 30)
    assert worst <= 1e-9


def test_state_feedback_agrees():
    py, cc = _nmpc(estimator="state"), compile_nmpc(_nmpc(estimator="state"), opt="-O1")
    sp, sc = tank_simulator(), tank_simulator()
    r, worst = np.array([1.0, 0.0]), 0.0
    for _ in range(30):
        up, uc = py.make_step(sp.x.copy(), r), cc.make_step(sc.x.copy(), r)
        worst = max(worst, float(np.max(np.abs(up - uc))))
        sp.make_step(up)
        sc.make_step(uc)
    assert worst <= 1e-9


@pytest.mark.parametrize("make", [
    lambda: _nmpc(settings={"solver": "sqp"}),
    lambda: _nmpc(settings={"formulation": "structured"}),
    lambda: _nmpc(fallback=FallbackSettings()),  # the derived innovation gate
    lambda: _nmpc(fallback=FallbackSettings(max_innovation=np.inf, accept=("solved",))),
    lambda: _nmpc(state_bounds=([-np.inf] * 6, [np.inf] * 6)),
    lambda: _nmpc(backend="proxqp"),
])
def test_out_of_scope_is_refused(make):
    with pytest.raises(CodegenError, match="not supported in generated C yet"):
        compile_nmpc(make())


def test_refuses_a_stepped_controller():
    c = _nmpc()
    c.make_step(np.zeros(2), np.array([1.0, 0.0]))
    with pytest.raises(CodegenError, match="before its first step"):
        compile_nmpc(c)
