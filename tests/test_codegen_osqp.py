"""The OSQP variant (condensed QP, OSQP's embedded code) against Python OSQP and Hildreth."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_casadi.codegen import CompiledController, build_shared, generate
from mpc_casadi.codegen.build import compile_objects, nm_undefined
from mpc_casadi.codegen.osqp_variant import embedded_settings
from mpc_casadi.delphin2.c_trace import errors, record, replay
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.qp.solvers.osqp_ import OSQPSettings

STEPS = 150
RHO = 0.1  # fixed ADMM step (embedded mode 1 has no adaptive rho): OSQP's default
SETTINGS = OSQPSettings(eps_abs=1e-6, eps_rel=1e-6, max_iter=4000, rho=RHO)
# Stated tolerances. Same algorithm, same data, same order of operations as Python OSQP:
# observed 3e-14 N (double) and 1.5e-5 N (float, binary32 rounding inside ADMM).
TOL_VS_PY_OSQP = {"double": 1e-9, "float": 1e-4}
# Against the exact condensed QP (Hildreth, every answer SOLVED here): OSQP's own accuracy at
# eps 1e-6 on the same QP, observed 9e-7 N (double).
TOL_VS_EXACT = {"double": 1e-5, "float": 1e-4}


@pytest.fixture(scope="module")
def case():
    ctrl = delphin2_controller(PAPER_FIG2)
    tr = record(ctrl, STEPS)
    assert set(tr.statuses) == {"solved"}  # the reference is the exact QP optimum
    py = MPCController(
        ctrl.plant, ctrl.settings, ctrl.constraints,
        backend="osqp", backend_settings=embedded_settings(SETTINGS),
        observer=ctrl.observer, u0=ctrl.constraints.u_min, fallback=ctrl.fallback,
    )
    assert py.backend.settings.rho == RHO and not py.backend.settings.adaptive_rho
    py_out = replay(_PyAdapter(py), tr)
    return ctrl, tr, py_out


class _PyAdapter:
    """Give a Python controller the CompiledController attributes replay() reads."""

    def __init__(self, c):
        self.c = c

    def reset(self):
        self.c.reset()

    def make_step(self, y, r):
        return self.c.make_step(y, r)

    @property
    def status(self):
        return self.c.log[-1].status

    @property
    def source(self):
        return self.c.log[-1].source

    @property
    def iterations(self):
        return self.c.log[-1].iterations


@pytest.mark.parametrize("precision", ["double", "float"])
def test_osqp_variant_against_python_osqp_and_exact(tmp_path, case, precision):
    ctrl, tr, py_out = case
    res = generate(ctrl, tmp_path / "b", variant="osqp", precision=precision, prefix="mo",
                   osqp_settings=SETTINGS)
    assert res.dims["nz"] == 16 and res.settings["osqp_polishing"] is False  # ΔU only
    cc = CompiledController(res, build_shared(res))
    out = replay(cc, tr)
    err_py, _ = errors(out["u"], py_out["u"])
    err_exact, _ = errors(out["u"], tr.u)
    print(f"\nosqp {precision}: vs python osqp {err_py:.3g}, vs exact {err_exact:.3g}, "
          f"iterations mean {out['iterations'].mean():.0f}")
    assert err_py <= TOL_VS_PY_OSQP[precision]
    assert err_exact <= TOL_VS_EXACT[precision]
    if precision == "double":
        assert out["statuses"] == py_out["statuses"]
        np.testing.assert_array_equal(out["iterations"], py_out["iterations"])
    objs = compile_objects(res, tmp_path / "obj")
    assert not nm_undefined(objs) & {"malloc", "calloc", "realloc", "free"}


@pytest.mark.parametrize("tuning", [ONBOARD, PAPER_FIG2], ids=["onboard", "paper"])
def test_both_variants_agree_in_closed_loop_on_the_presets(tmp_path, tuning):
    """Each compiled variant drives its own tank plant (same noise) with default settings."""
    from mpc_casadi.delphin2.presets import tank_simulator

    ctrl = delphin2_controller(tuning)
    runs = {}
    for variant in ("hildreth", "osqp"):
        res = generate(ctrl, tmp_path / variant, variant=variant, prefix="cl")
        cc = CompiledController(res, build_shared(res))
        sim = tank_simulator(seed=3, u0=ctrl.initial_input)
        y, u, it, st = sim.measure(), [], [], []
        for _ in range(300):
            u.append(cc.make_step(y, [1.0, 0.0]))
            it.append(cc.iterations)
            st.append(cc.status)
            y = sim.make_step(u[-1])
        runs[variant] = (np.array(u), np.array(it), st)
    u_h, _, _ = runs["hildreth"]
    u_o, it_o, st_o = runs["osqp"]
    assert {s.value for s in st_o} == {"solved"}
    assert it_o.max() < embedded_settings().max_iter  # converged on every step
    assert np.max(np.abs(u_o - u_h)) <= 1e-4
    assert np.max(np.abs(u_o[0] - u_h[0])) <= 1e-4  # the first input too (was 0.772 vs 0.988)
