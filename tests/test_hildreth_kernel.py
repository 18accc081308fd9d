"""The compiled Hildreth sweep gives the same numbers as the pure-Python sweep it replaces."""

import numpy as np
import pytest

from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.linear.formulation import CondensedFormulation
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.solvers import _hildreth_kernel
from mpc_casadi.qp.solvers.hildreth import HildrethBackend, HildrethSettings
from mpc_casadi.qp.testsets import load_testset

pytestmark = pytest.mark.skipif(_hildreth_kernel.load() is None, reason="no C compiler")


def problems():
    out = dict(load_testset())
    p = delphin2_linear(variant="paper").discretize(0.1)
    lim = InputConstraints([0.7, 0.7], [10.0, 10.0], [-2.0, -2.0], [2.0, 2.0])
    f = CondensedFormulation.build(p, MPCSettings(50, 8, 0.2), lim)
    rng = np.random.default_rng(0)
    for k in range(10):
        x = np.concatenate([rng.normal(scale=0.05, size=6), [rng.uniform(0, 3), 0.0]])
        out[f"delphin2_{k}"] = f.problem(x, np.array([2.5, 0.0]), np.array([5.0, 5.0]))
    return out


@pytest.mark.parametrize("settings", [HildrethSettings.paper(), HildrethSettings()],
                         ids=["paper", "accurate"])
def test_compiled_and_python_sweeps_are_identical(settings, monkeypatch):
    probs = problems()
    results = {}
    for use in (True, False):
        monkeypatch.setattr(HildrethBackend, "use_kernel", use)
        results[use] = {n: HildrethBackend(p, settings).solve() for n, p in probs.items()}
    iterated = 0
    for name in probs:
        a, b = results[True][name], results[False][name]
        assert a.status is b.status, name
        assert a.iterations == b.iterations, name
        np.testing.assert_array_equal(a.x, b.x, err_msg=name)
        iterated += a.iterations > 0
    assert iterated >= 20, "the comparison must include problems that need sweeps"


def test_infeasible_problem_detected_by_both():
    from mpc_casadi import QPProblem, SolverStatus

    G = np.array([[1.0, 0.0], [-1.0, 0.0]])
    prob = QPProblem(np.eye(2), np.zeros(2), G, np.array([-1.0, -1.0]))  # x0 ≤ −1 and x0 ≥ 1
    for use in (True, False):
        HildrethBackend.use_kernel = use
        try:
            sol = HildrethBackend(prob, HildrethSettings(max_iter=5000)).solve()
        finally:
            HildrethBackend.use_kernel = True
        assert sol.status is SolverStatus.PRIMAL_INFEASIBLE
