"""Property-based tests of the generated C step: limits always hold, and it stays Python's twin."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpc_casadi.codegen import CompiledController, build_shared, generate
from mpc_casadi.delphin2.presets import ONBOARD, PAPER_FIG2, delphin2_controller
from mpc_casadi.qp.solvers.hildreth import HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")

CASES = {
    "onboard": lambda: delphin2_controller(ONBOARD),
    "stress": lambda: delphin2_controller(
        dataclasses.replace(PAPER_FIG2, constrained_moves=None),
        backend_settings=HildrethSettings(max_iter=30, tol=1e-20),
        fallback=FallbackSettings(max_primal_residual=1e-3, max_innovation=0.5),
    ),
}

finite = st.floats(-5.0, 5.0, allow_nan=False)
odd = st.sampled_from([np.nan, np.inf, -np.inf, 1e12, -1e12, 1e300])
value = st.one_of(finite, finite, finite, finite, odd)
sample = st.tuples(value, value, st.floats(0.0, 3.0), st.floats(-0.5, 0.5))
sequence = st.lists(sample, min_size=5, max_size=40)


@pytest.fixture(scope="module", params=list(CASES))
def pair(request, tmp_path_factory):
    make = CASES[request.param]
    res = generate(make(), tmp_path_factory.mktemp(f"prop_{request.param}"), precision="double")
    return make(), CompiledController(res, build_shared(res))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seq=sequence)
def test_c_step_keeps_limits_and_matches_python(pair, seq):
    py, cc = pair
    py.reset()
    cc.reset()
    lim = py.constraints
    u_prev = py.initial_input
    # Once an absurd *finite* sample (|y| ≥ 1e12) has entered the observer, C and Python compute
    # with catastrophic cancellation at that magnitude (ulp ≈ 1e-4): from then on only the limits
    # are compared. NaN/inf samples are rejected before any arithmetic and keep the twins exact.
    twins = True
    for y0, y1, r0, r1 in seq:
        y, r = np.array([y0, y1]), np.array([r0, r1])
        if np.any(np.isfinite(y) & (np.abs(y) >= 1e12)):
            twins = False
        u_c = cc.make_step(y, r)
        u_p = py.make_step(y, r)
        assert np.all(np.isfinite(u_c))
        assert np.all(u_c >= lim.u_min - 1e-12) and np.all(u_c <= lim.u_max + 1e-12)
        du = u_c - u_prev
        assert np.all(du >= lim.du_min - 1e-12) and np.all(du <= lim.du_max + 1e-12)
        assert np.all(np.isfinite(u_p))
        if twins:
            np.testing.assert_allclose(u_c, u_p, rtol=0, atol=1e-9)
            assert cc.source == py.log[-1].source
        u_prev = u_c
