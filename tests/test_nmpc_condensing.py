"""The CasADi condensing's two constructions against the numpy condensing, and its size rule."""

from __future__ import annotations

import numpy as np
import pytest

from mpc_casadi import InputConstraints
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.delphin2 import delphin2_model
from mpc_casadi.nmpc import NMPCController, NMPCSettings
from mpc_casadi.nmpc.condensing import (
    INTERVAL_MAX_MOVES,
    CasadiCondensing,
    compiled_condensing_pays,
    condensing_graph,
)

DT = 0.1


def _ctrl(Nc: int, N: int = 20, **kw) -> NMPCController:
    model = delphin2_model()
    c = InputConstraints(u_min=-10.0, u_max=10.0, du_min=-0.3, du_max=0.3)
    s = NMPCSettings(Np=N, dt=DT, Nc=Nc, du_weight=1.25, output_weight=[200.0, 30.0], **kw)
    return NMPCController(model, s, c, backend="qpsolvers:quadprog", x0=np.zeros(model.nx))


def _point(ctrl: NMPCController) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Z, U = ctrl.trajectory
    rng = np.random.default_rng(3)
    return (Z + 0.02 * rng.standard_normal(Z.shape), U + 0.5 * rng.standard_normal(U.shape),
            np.array([0.4, -0.2]))


@pytest.mark.parametrize("graph", ["interval", "mx"])
@pytest.mark.parametrize("weights", [{}, {"state_weight": [1.0, 0.5, 2.0, 0.1, 0.0, 3.0],
                                          "terminal_weight": [50.0, 5.0],
                                          "input_weight": 0.3, "input_ref": 1.0}])
def test_both_graphs_reproduce_the_numpy_condensing(graph, weights):
    """Every QP block and the state map agree with MultipleShootingOCP.condensed to 1e-12."""
    ctrl = _ctrl(4, **weights)
    ocp = ctrl.ocp
    Z, U, up = _point(ctrl)
    ref = ocp.condensed(ocp.linearize(Z, U), up)
    new = CasadiCondensing(ocp, graph=graph).subproblem(Z, U, up)
    for name in ("P", "q0", "Qz", "Qr", "G", "h0", "Hz"):
        a, b = getattr(ref, name), getattr(new, name)
        scale = max(1.0, float(np.abs(a).max()))
        assert np.abs(a - b).max() <= 1e-12 * scale, name
    rng = np.random.default_rng(4)
    dz0, x = 0.01 * rng.standard_normal(ocp.nz), rng.standard_normal(ocp.n_du)
    for a, b in zip(new.step(x, dz0), ref.step(x, dz0), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-11)
    # the Hessian is exactly symmetric and its input-cost part is the constant one
    np.testing.assert_array_equal(new.P, new.P.T)
    assert np.abs(ref.P - ocp.Hu).max() > 1e-3  # the outputs weigh in: not a trivial check


def test_the_size_rule_and_the_override():
    small, large = _ctrl(3, N=10), _ctrl(INTERVAL_MAX_MOVES // 2 + 1, N=20)
    assert small.ocp.n_du <= INTERVAL_MAX_MOVES < large.ocp.n_du
    assert condensing_graph(small.ocp) == "interval"
    assert condensing_graph(large.ocp) == "mx"
    # compile=True condenses in generated C with the interval graph, numpy above it (Delphin2)
    assert compiled_condensing_pays(small.ocp) and not compiled_condensing_pays(large.ocp)
    assert CasadiCondensing(small.ocp).graph == "interval"
    assert CasadiCondensing(small.ocp, graph="mx").graph == "mx"
    with pytest.raises(ValidationError, match="'sparse'"):
        CasadiCondensing(small.ocp, graph="sparse")
