"""The NMPC RTI step in generated C against the Python RTI (closed loops, gate, float, refusals)."""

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
GATED = FallbackSettings()  # the default: the derived innovation gate (1.16 m, 1.25 rad here)
NAN = np.full(2, np.nan)
#: NaN samples, two outliers the gate rejects, a 12-step jump to 3 m (re-acquired after 10
#: samples; the true depth is then rejected until it is re-acquired 10 samples later).
FAULTS = {40: NAN, 41: NAN, 90: NAN, 60: np.array([5.0, 0.0]), 61: np.array([5.0, 0.0]),
          **{k: np.array([3.0, 0.0]) for k in range(100, 112)}}
#: Float step against the double Python RTI: measured max |Δu| 5.7e-6-1.05e-5 N over 150-300
#: step closed loops (experiments/nmpc_codegen/run_embedded.py); 1e-4 N is ~10x the largest
#: and 1e-5 of the 0.7-10 N input range (float's relative rounding is 6e-8).
FLOAT_TOL = 1e-4


def _nmpc(backend: str = "daqp", fallback: FallbackSettings = NO_GATE, **kw) -> NMPCController:
    opts = {"Np": 50, "dt": 0.1, "Nc": 8, "output_weight": [20.0, 50.0], "solver": "rti"}
    s = NMPCSettings(**{**opts, **kw.pop("settings", {})})
    return NMPCController(delphin2_model(), s, ONBOARD_LIMITS, backend=backend, x0=X0, u0=U0,
                          fallback=fallback, **kw)


def _loops(py: NMPCController, cc, steps: int, y_fault=None, out=None):
    """Both controllers on their own tank simulator (same noise); worst |u_py − u_c|.

    ``y_fault``: step -> the measurement both controllers see instead; ``out``: a dict that
    receives the C step's gate verdicts and both simulators' depths.
    """
    sp, sc = tank_simulator(), tank_simulator()
    yp, yc = sp.measure(), sc.measure()
    r = np.array([1.0, 0.0])
    worst, us, gates, depths = 0.0, [], [], []
    for k in range(steps):
        if y_fault is not None and k in y_fault:
            yp = yc = np.array(y_fault[k], dtype=float)
        up, uc = py.make_step(yp, r), cc.make_step(yc, r)
        worst = max(worst, float(np.max(np.abs(up - uc))))
        us.append(uc)
        gates.append(cc.last_info["gate"])
        yp, yc = sp.make_step(up), sc.make_step(uc)
        depths.append((sp.x[0], sc.x[0]))
    if out is not None:
        out["gates"], out["depths"] = np.array(gates), np.array(depths)
    return worst, np.array(us)


@pytest.fixture(scope="module")
def pair():
    return _nmpc(fallback=GATED), compile_nmpc(_nmpc(fallback=GATED), opt="-O1")


def test_closed_loop_agrees_with_python_rti(pair):
    """The default controller (derived gate): NaN samples, rejected outliers, re-acquisitions."""
    py, cc = pair
    assert py._gate.limit is not None
    rec: dict = {}
    worst, us = _loops(py, cc, 135, y_fault=FAULTS, out=rec)
    assert worst <= 1e-9
    g = rec["gates"]
    assert np.all(g[[60, 61, *range(100, 109)]] == 1)  # outliers and the jump: rejected
    assert np.nonzero(g == 2)[0].tolist() == [109, 121]  # the jump, then the true depth
    assert np.all(g[[40, 41, 90]] == 0)  # a NaN sample never reaches the gate
    assert py.counters.reacquired == 2
    assert py.counters.invalid_measurement == 3 + int(np.sum(g == 1))
    assert cc.counters.qp == 135 and py.counters.qp == 135
    assert cc.counters.reacquired == py.counters.reacquired
    assert cc.counters.invalid_measurement == py.counters.invalid_measurement
    assert np.all(us >= 0.7 - 1e-12) and np.all(us <= 10.0 + 1e-12)
    assert np.all(np.abs(np.diff(us, axis=0)) <= 2.0 + 1e-12)
    z, _, _ = cc.state()
    assert np.max(np.abs(z - py.estimator.z_hat)) <= 1e-9
    assert abs(us[-1].sum() - py.u.sum()) <= 1e-9


def test_float_step_follows_python_rti():
    """float (CasADi, DAQP and the step in single precision) against the double Python RTI."""
    py = _nmpc(fallback=GATED)
    cc = compile_nmpc(_nmpc(fallback=GATED), opt="-O1", precision="float")
    assert cc.bundle.precision == "float" and "-DDAQP_SINGLE_PRECISION" in cc.bundle.cflags
    rec: dict = {}
    faults = {k: v for k, v in FAULTS.items() if k < 70}
    worst, us = _loops(py, cc, 180, y_fault=faults, out=rec)
    assert 0.0 < worst <= FLOAT_TOL  # not the double step: float rounding is visible
    assert np.all(rec["gates"][[60, 61]] == 1) and not np.any(rec["gates"] == 2)
    depth = rec["depths"]
    assert np.max(np.abs(depth[:, 0] - depth[:, 1])) <= 1e-4
    # surface -> 1 m settles in float too (within 5 cm after 13.8 s in double and float)
    assert np.all(np.abs(depth[150:, 1] - 1.0) <= 0.05)
    assert cc.counters.qp == 180
    # the hard limits in double (float(0.7) < 0.7: the C step rounds toward the inside)
    assert np.all(us >= 0.7) and np.all(us <= 10.0)
    assert np.all(np.abs(np.diff(us, axis=0)) <= 2.0)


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
    """State feedback with the derived gate (one limit per state): an outlier is rejected."""
    py = _nmpc(estimator="state", fallback=GATED)
    cc = compile_nmpc(_nmpc(estimator="state", fallback=GATED), opt="-O1")
    sp, sc = tank_simulator(), tank_simulator()
    r, worst, gates = np.array([1.0, 0.0]), 0.0, []
    for k in range(30):
        xp, xc = sp.x.copy(), sc.x.copy()
        if k in (12, 13):  # a depth 5 m off
            xp[0] += 5.0
            xc[0] += 5.0
        up, uc = py.make_step(xp, r), cc.make_step(xc, r)
        worst = max(worst, float(np.max(np.abs(up - uc))))
        gates.append(cc.last_info["gate"])
        sp.make_step(up)
        sc.make_step(uc)
    assert worst <= 1e-9
    assert np.nonzero(gates)[0].tolist() == [12, 13] and py.counters.invalid_measurement == 2


@pytest.mark.parametrize("make", [
    lambda: _nmpc(settings={"solver": "sqp"}),
    lambda: _nmpc(settings={"formulation": "structured"}),
    lambda: _nmpc(fallback=FallbackSettings(max_innovation=np.inf, accept=("solved",))),
    lambda: _nmpc(state_bounds=([-np.inf] * 6, [np.inf] * 6)),
    lambda: _nmpc(backend="proxqp"),
])
def test_out_of_scope_is_refused(make):
    with pytest.raises(CodegenError, match="not supported in generated C yet"):
        compile_nmpc(make())


def test_unknown_precision_is_refused():
    with pytest.raises(CodegenError, match="precision"):
        compile_nmpc(_nmpc(), precision="half")


def test_refuses_a_stepped_controller():
    c = _nmpc()
    c.make_step(np.zeros(2), np.array([1.0, 0.0]))
    with pytest.raises(CodegenError, match="before its first step"):
        compile_nmpc(c)


def _tank(x0: float) -> NMPCController:
    """The restricted-domain tank ẋ = −√x + u of tests/test_nmpc_domain.py, condensed, DAQP."""
    import casadi as ca

    import mpc_casadi as mc

    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    s = NMPCSettings(Np=20, dt=0.5, Nc=5, output_weight=1.0, du_weight=0.1, substeps=10,
                     solver="rti", formulation="condensed")
    limits = mc.InputConstraints(u_min=[0.0], u_max=[2.0], du_min=[-1.0], du_max=[1.0])
    return NMPCController(mc.Model(x, u, -ca.sqrt(x) + u, x), s, limits, x0=[x0], u0=[1.0],
                          backend="daqp", fallback=NO_GATE, record=True)


def _tank_plant(x: float, u: float) -> float:
    for _ in range(50):  # 0.5 s by Euler steps, the level clamped at 0 (the tank empties)
        x = max(x + 0.01 * (-np.sqrt(max(x, 0.0)) + u), 0.0)
    return x


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize(("r", "x0", "steps", "kinds"), [
    (0.0, 0.3, 60, {"shifted", "half", "hold", "anchor"}),  # the boundary, set-point 0
    (2.0, 0.0, 20, {None, "estimate", "shifted"}),  # from the empty tank (√x: infinite slope)
])
def test_domain_boundary_guess_candidates_agree_with_python(r, x0, steps, kinds):
    """The ordered guess candidates in C (the anchor: the last finite linearisation point; the
    feedback phase's build at the corrected estimate) and the EKF's hold where only RK4 leaves
    the domain: the same statuses, sources, re-seeds and inputs as Python, step by step, on
    Python's closed-loop measurements (measured: |Δu| ≤ 7.4e-16; 25 of 60 steps on the anchor
    at set-point 0)."""
    py, cc = _tank(x0), compile_nmpc(_tank(x0), opt="-O0")
    x, used = x0, []
    for _ in range(steps):
        up, uc = py.make_step([x], [r]), cc.make_step([x], [r])
        assert abs(up[0] - uc[0]) <= 1e-9
        a, b = py.log[-1], cc.log[-1]
        assert (a.status, a.source) == (b.status, b.source)
        assert cc.last_info["reseeds"] == py.reseeds
        assert np.max(np.abs(cc.state()[0] - py.estimator.z_hat)) <= 1e-9
        used.append(cc.last_info["guess"])
        x = _tank_plant(x, up[0])
    assert set(used) == kinds
    assert cc.counters == py.counters
    if r == 0.0:
        assert used.count("anchor") >= 10 and abs(x - r) < 0.01


def test_init_samples_with_the_gate_agrees_with_python():
    """The default Delphin2 NMPC (derived gate) with init_samples=3: the C step waits for three
    agreeing samples (a glitch, a NaN and a disagreeing sample restart the count), holds and
    never solves before, then re-initialises the EKF on the third and solves; afterwards the
    gate rejects and re-acquires as usual. Records, counters and inputs as Python's."""
    from mpc_casadi.delphin2.nmpc_study import NMPC_FIG2, delphin2_nmpc

    fb = FallbackSettings(init_samples=3)
    py = delphin2_nmpc(NMPC_FIG2, fallback=fb, record=True)
    cc = compile_nmpc(delphin2_nmpc(NMPC_FIG2, fallback=fb, record=True), opt="-O0")
    assert cc.bundle.dims["INIT_SAMPLES"] == 3 and cc.bundle.dims["GATE"] == 1
    sim = tank_simulator()
    y0 = sim.measure()
    early = {0: np.array([8.0, 0.0]), 1: y0, 2: NAN, 3: y0, 4: y0 + np.array([3.0, 0.0])}
    faults = {**early, **{k: np.array([5.0, 0.0]) for k in (20, 21)}}
    r, y, gates = np.array([1.0, 0.0]), y0, []
    for k in range(40):
        y = faults.get(k, y)
        up, uc = py.make_step(y, r), cc.make_step(y, r)
        assert np.max(np.abs(up - uc)) <= 1e-9, k
        gates.append(cc.last_info["gate"])
        y = sim.make_step(up)
    # waits: 0 (8 m), 1, 3 (a NaN between), 4 (3 m off), 5, 6 -> initialised at step 7
    assert gates[:8] == [3, 3, 0, 3, 3, 3, 3, 0] and cc.last_info["initialized"]
    assert [a.source for a in py.log[:7]] == ["hold"] * 7 and py.log[7].source == "qp"
    assert gates[20:22] == [1, 1]
    for a, b in zip(py.log, cc.log, strict=True):
        assert (a.status, a.source, a.measurement_ok) == (b.status, b.source, b.measurement_ok)
        assert np.max(np.abs(a.x_hat - b.x_hat)) <= 1e-9
    assert cc.counters == py.counters
    assert py.counters.invalid_measurement == 1 + 6 + 2  # the NaN, six waits, two outliers
