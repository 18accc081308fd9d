"""The OSQP variant (sparse formulation, OSQP's embedded code) against Python OSQP and Hildreth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mpc_casadi.backend import VerifySettings
from mpc_casadi.codegen import CompiledController, build_shared, generate
from mpc_casadi.codegen.build import compile_objects, nm_undefined
from mpc_casadi.codegen.osqp_variant import embedded_settings
from mpc_casadi.codegen.verify import errors, record, replay
from mpc_casadi.controller import MPCController
from mpc_casadi.models.delphin2_mpc import PAPER_FIG2, delphin2_controller
from mpc_casadi.solvers.osqp_ import OSQPSettings

STEPS = 150
RHO = 10.0  # fixed ADMM step (embedded mode 1 has no adaptive rho)
SETTINGS = OSQPSettings(eps_abs=1e-5, eps_rel=1e-5, max_iter=20000, rho=RHO)
# Stated tolerances. Same algorithm, same data, same order of operations as Python OSQP:
# observed ≈ 1e-9 N (double); 1e-6 N leaves room for ADMM's amplification of rounding.
TOL_VS_PY_OSQP = {"double": 1e-6, "float": 5e-2}
# Against the exact condensed QP (Hildreth, every answer SOLVED here) the gap is OSQP's own
# accuracy at eps 1e-5 on this ill-conditioned sparse problem: observed ≈ 1e-2 N.
TOL_VS_EXACT = 5e-2


@pytest.fixture(scope="module")
def case():
    ctrl = delphin2_controller(PAPER_FIG2)
    tr = record(ctrl, STEPS)
    assert set(tr.statuses) == {"solved"}  # the reference is the exact QP optimum
    py = MPCController(
        ctrl.plant, dataclasses.replace(ctrl.settings, formulation="sparse"), ctrl.constraints,
        backend="osqp", backend_settings=embedded_settings(SETTINGS),
        observer=ctrl.observer, u0=ctrl.constraints.u_min, fallback=ctrl.fallback,
    )
    assert py.backend.settings.rho == RHO and not py.backend.settings.adaptive_rho
    # the C port still checks primal and dual residuals only (the 0.1 rule): compare statuses
    # under that rule (the full Python check rejects some of these eps-1e-5 answers by their gap)
    py.backend.verify = VerifySettings(rule="residuals")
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
    assert res.dims["nz"] == 16 + 50 * 8 and res.settings["osqp_polishing"] is False
    cc = CompiledController(res, build_shared(res))
    if precision == "float":  # binary32 cannot meet eps 1e-5: every solve runs 20000 iterations
        n = 40
        tr = dataclasses.replace(tr, y=tr.y[:n], r=tr.r[:n], u=tr.u[:n])
        py_out = {k: v[:n] for k, v in py_out.items()}
    out = replay(cc, tr)
    err_py, _ = errors(out["u"], py_out["u"])
    err_exact, _ = errors(out["u"], tr.u)
    print(f"\nosqp {precision}: vs python osqp {err_py:.3g}, vs exact {err_exact:.3g}, "
          f"iterations mean {out['iterations'].mean():.0f}")
    assert err_py <= TOL_VS_PY_OSQP[precision]
    assert err_exact <= TOL_VS_EXACT
    if precision == "double":
        assert out["statuses"] == py_out["statuses"]
        np.testing.assert_array_equal(out["iterations"], py_out["iterations"])
    objs = compile_objects(res, tmp_path / "obj")
    assert not nm_undefined(objs) & {"malloc", "calloc", "realloc", "free"}
