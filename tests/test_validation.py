"""Build-time validation (typed errors naming the bad value) and run-time input checks.

Build time: every bad model, matrix, horizon, weight, bound, initial input, backend name or
settings value raises a subclass of :class:`MpcCasadiError` whose message names the offending
value and what was expected.

Run time: a NaN / infinite / wrong-shape measurement or set-point never reaches the QP backend;
the documented behaviour (``on_invalid_input="hold"``: skip the correction / reuse the last
set-point, flagged in the step record; ``"raise"``: ValidationError; wrong shape: always
DimensionError) is checked with a spy backend that records every vector pushed into it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from mpc_casadi.core import errors
from mpc_casadi.core.constraints import InputConstraints
from mpc_casadi.core.errors import (
    BackendNotAvailableError,
    DimensionError,
    MpcCasadiError,
    ValidationError,
)
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.model import Model
from mpc_casadi.core.status import SolverStatus
from mpc_casadi.delphin2 import delphin2_linear
from mpc_casadi.delphin2.presets import ONBOARD_LIMITS
from mpc_casadi.estimation.observer import AugmentedObserver
from mpc_casadi.linear.controller import MPCController
from mpc_casadi.linear.settings import MPCSettings
from mpc_casadi.qp.solvers import available_backends
from mpc_casadi.qp.solvers.hildreth import HildrethBackend, HildrethSettings
from mpc_casadi.shell.fallback import FallbackSettings

#: The onboard Delphin2 controller model: 4 states (Z, Ż, θ, θ̇), 2 thrusts, ZOH at 0.1 s.
PLANT = delphin2_linear(variant="paper", thruster_lag=False).discretize(0.1)
SMALL = MPCSettings(Np=20, Nc=4, du_weight=12.0, constrained_moves=1)
R = np.array([1.0, 0.0])


class SpyBackend(HildrethBackend):
    """Hildreth, recording every vector pushed by ``update`` and every ``solve`` call."""

    def __init__(self, *args, **kwargs):
        self.updates: list[dict[str, np.ndarray]] = []
        self.solves = 0
        super().__init__(*args, **kwargs)

    def update(self, **vectors):
        self.updates.append(
            {k: np.array(v, dtype=float) for k, v in vectors.items() if v is not None}
        )
        super().update(**vectors)

    def solve(self):
        self.solves += 1
        return super().solve()


def make_ctrl(
    policy: str = "hold", settings: HildrethSettings | None = None, **kwargs
) -> MPCController:
    ctrl = MPCController(
        PLANT,
        SMALL,
        ONBOARD_LIMITS,
        u0=[2.4, 2.6],
        fallback=FallbackSettings(on_invalid_input=policy),
        **kwargs,
    )
    ctrl.backend = SpyBackend(ctrl.formulation.template(), settings or HildrethSettings())
    return ctrl


def assert_all_vectors_finite(spy: SpyBackend) -> None:
    for upd in spy.updates:
        for key, vec in upd.items():
            if key == "h":  # h may hold +inf for an absent bound, never NaN
                assert not np.any(np.isnan(vec)), f"NaN reached the solver in {key}"
            else:
                assert np.all(np.isfinite(vec)), f"non-finite {key} reached the solver: {vec}"


def warm_up(ctrl: MPCController, n: int = 5) -> None:
    for k in range(n):
        ctrl.make_step([0.1 * k, 0.0], R)


# ----------------------------------------------------------------------------------------------
# the exception hierarchy
# ----------------------------------------------------------------------------------------------
def test_every_error_class_derives_from_one_root():
    classes = [
        v
        for v in vars(errors).values()
        if isinstance(v, type) and issubclass(v, Exception) and v.__module__ == errors.__name__
    ]
    assert len(classes) >= 6
    for cls in classes:
        assert issubclass(cls, MpcCasadiError), cls
    assert issubclass(DimensionError, ValidationError)
    assert issubclass(ValidationError, ValueError)  # callers catching ValueError still work


# ----------------------------------------------------------------------------------------------
# models and matrices
# ----------------------------------------------------------------------------------------------
def test_linear_model_non_square_A_names_A_and_its_shape():
    with pytest.raises(DimensionError, match=r"A must be square.*\(2, 3\)"):
        LinearModel(np.zeros((2, 3)), np.zeros((2, 1)), np.zeros((1, 2)))


def test_linear_model_B_with_wrong_rows_names_expected_shape():
    with pytest.raises(DimensionError, match=r"B must have shape \(3, any\), got \(2, 1\)"):
        LinearModel(np.eye(3), np.zeros((2, 1)), np.zeros((1, 3)))


def test_linear_model_C_with_wrong_columns_names_expected_shape():
    with pytest.raises(DimensionError, match=r"C must have shape \(any, 3\), got \(1, 2\)"):
        LinearModel(np.eye(3), np.zeros((3, 1)), np.zeros((1, 2)))


def test_linear_model_nan_entry_is_rejected():
    A = np.eye(2)
    A[0, 1] = np.nan
    with pytest.raises(ValidationError, match="A contains NaN"):
        LinearModel(A, np.ones((2, 1)), np.ones((1, 2)))


@pytest.mark.parametrize("dt", [0.0, -0.1, np.inf, np.nan])
def test_linear_model_bad_sample_time(dt):
    with pytest.raises(ValidationError, match="dt must be a finite number > 0"):
        LinearModel(np.eye(1), np.ones((1, 1)), np.ones((1, 1)), dt)


def test_casadi_model_rhs_length_must_match_states():
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u", 1)
    with pytest.raises(DimensionError, match="rhs must have 2 rows"):
        Model(x=x, u=u, rhs=ca.vertcat(x[0] + u), y=x[0])


def test_casadi_model_free_symbol_is_named():
    x = ca.SX.sym("x", 1)
    u = ca.SX.sym("u", 1)
    p = ca.SX.sym("mystery")
    with pytest.raises(ValidationError, match="mystery"):
        Model(x=x, u=u, rhs=x + p * u, y=x)


def test_controller_needs_discrete_plant():
    cont = delphin2_linear(variant="paper", thruster_lag=False)
    with pytest.raises(ValidationError, match="discretize"):
        MPCController(cont, SMALL, ONBOARD_LIMITS)


def test_controller_plant_must_be_linear_model():
    with pytest.raises(ValidationError, match="plant must be a LinearModel, got dict"):
        MPCController({"A": 1}, SMALL)


def test_controller_settings_type_checked():
    with pytest.raises(ValidationError, match="settings must be MPCSettings, got dict"):
        MPCController(PLANT, {"Np": 10})


def test_observer_for_another_model_is_a_dimension_error():
    other = LinearModel(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), 0.1)
    obs = AugmentedObserver.dual_lqr(other)
    with pytest.raises(DimensionError, match=r"observer is for 2 states / 1 outputs.*6 / 2"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, observer=obs)


# ----------------------------------------------------------------------------------------------
# horizons, weights, settings values
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [0, -3, 2.0, 2.5, True, False, np.bool_(True), "10", None])
@pytest.mark.parametrize("field", ["Np", "Nc"])
def test_horizons_must_be_positive_integers(field, bad):
    kwargs = {"Np": 20, "Nc": 4}
    kwargs[field] = bad
    with pytest.raises(ValidationError, match=rf"{field} must be an integer ≥ 1, got {bad!r}"):
        MPCSettings(**kwargs)


def test_numpy_integer_horizons_are_accepted():
    s = MPCSettings(np.int64(20), np.int32(4))
    assert (s.Np, s.Nc) == (20, 4)


def test_control_horizon_cannot_exceed_prediction_horizon():
    with pytest.raises(ValidationError, match="Nc must be ≤ Np, got Nc=11 > Np=10"):
        MPCSettings(Np=10, Nc=11)


def test_nc_equal_np_is_allowed():
    assert MPCSettings(Np=5, Nc=5).Nc == 5


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan, np.inf, [1.0, 0.0], [1.0, -2.0]])
def test_du_weight_must_be_positive(bad):
    with pytest.raises(ValidationError, match="du_weight must be positive"):
        MPCSettings(Np=10, Nc=2, du_weight=bad)


@pytest.mark.parametrize("bad", [0.0, [0.0, 0.0], -1.0, [1.0, -0.5], np.nan, np.inf])
def test_output_weight_must_be_nonnegative_and_not_all_zero(bad):
    with pytest.raises(ValidationError, match="output_weight must be ≥ 0 and not all zero"):
        MPCSettings(Np=10, Nc=2, output_weight=bad)


def test_weight_vector_length_must_match_model():
    s = MPCSettings(Np=10, Nc=2, du_weight=[1.0, 2.0, 3.0])
    with pytest.raises(ValidationError, match="du_weight has 3 entries but the model has 2"):
        MPCController(PLANT, s, ONBOARD_LIMITS)
    s = MPCSettings(Np=10, Nc=2, output_weight=[1.0, 2.0, 3.0])
    with pytest.raises(ValidationError, match="output_weight has 3 entries but the model has 2"):
        MPCController(PLANT, s, ONBOARD_LIMITS)


def test_formulation_lists_allowed_values():
    with pytest.raises(ValidationError, match=r"\['condensed', 'sparse'\], got 'dense'"):
        MPCSettings(Np=10, Nc=2, formulation="dense")


@pytest.mark.parametrize("bad", [0, 3, 1.0, True])
def test_constrained_moves_validated(bad):
    with pytest.raises(ValidationError, match="constrained_moves"):
        MPCSettings(Np=10, Nc=2, constrained_moves=bad)


@pytest.mark.parametrize("bad", ["abc", {"r": 1}])
def test_non_numeric_weight_is_a_typed_error(bad):
    with pytest.raises(MpcCasadiError, match="du_weight"):
        MPCSettings(Np=10, Nc=2, du_weight=bad)


def test_fallback_accept_lists_allowed_statuses():
    with pytest.raises(ValidationError, match=r"must be one of \['solved',.*got 'solvd'"):
        FallbackSettings(accept=("solvd",))


def test_fallback_accept_as_plain_string_names_the_value():
    with pytest.raises(ValidationError, match="got 'solved'"):
        FallbackSettings(accept="solved")


def test_fallback_invalid_input_policy_lists_allowed_values():
    with pytest.raises(ValidationError, match=r"\['hold', 'raise'\], got 'ignore'"):
        FallbackSettings(on_invalid_input="ignore")


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan])
def test_fallback_residual_threshold_positive(bad):
    with pytest.raises(ValidationError, match="max_primal_residual must be > 0"):
        FallbackSettings(max_primal_residual=bad)


def test_hildreth_settings_values_are_checked():
    with pytest.raises(ValidationError, match="max_iter must be an integer ≥ 1, got 0"):
        HildrethSettings(max_iter=0)
    with pytest.raises(ValidationError, match=r"equalities must be one of \['pairs', 'reject'\]"):
        HildrethSettings(equalities="drop")
    with pytest.raises(ValidationError, match=r"warm_start must be one of \[True, False\]"):
        HildrethSettings(warm_start=1)


# ----------------------------------------------------------------------------------------------
# bounds
# ----------------------------------------------------------------------------------------------
def test_amplitude_bounds_must_be_ordered_and_the_bad_input_named():
    with pytest.raises(
        ValidationError, match=r"u_min must be ≤ u_max; violated for inputs \[1\].*u_min=\[5.0\]"
    ):
        InputConstraints(u_min=[0.7, 5.0], u_max=[10.0, 4.0])


def test_rate_bounds_must_be_ordered():
    with pytest.raises(ValidationError, match="du_min must be ≤ du_max"):
        InputConstraints(0.0, 1.0, du_min=1.0, du_max=-1.0)


@pytest.mark.parametrize(("du_min", "du_max"), [(0.1, 2.0), (-2.0, -0.1), (0.0, 0.0)])
def test_rate_bounds_must_contain_zero_and_leave_room(du_min, du_max):
    with pytest.raises(ValidationError, match=r"du_min|rate bounds"):
        InputConstraints(0.0, 1.0, du_min=du_min, du_max=du_max)


def test_nan_bound_rejected():
    with pytest.raises(ValidationError, match="u_max contains NaN"):
        InputConstraints(0.0, np.nan)


@pytest.mark.parametrize(("lo", "hi"), [(np.inf, np.inf), (-np.inf, -np.inf)])
def test_amplitude_bound_cannot_exclude_every_finite_input(lo, hi):
    with pytest.raises(ValidationError, match=r"u_min|u_max"):
        InputConstraints(lo, hi)


def test_constraints_for_wrong_number_of_inputs():
    cons = InputConstraints([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(DimensionError, match="constraints are for 3 inputs but the model has 2"):
        MPCController(PLANT, SMALL, cons)


def test_scalar_constraints_broadcast_to_every_input():
    ctrl = MPCController(PLANT, SMALL, InputConstraints(0.7, 10.0, -2.0, 2.0))
    assert ctrl.constraints.nu == 2
    np.testing.assert_array_equal(ctrl.constraints.u_max, [10.0, 10.0])


@pytest.mark.parametrize("u0", [[0.5, 2.0], [2.0, 10.5], [1e9, 1.0]])
def test_initial_input_outside_bounds_is_named(u0):
    with pytest.raises(ValidationError, match=r"u0 must lie inside \[u_min, u_max\]"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, u0=u0)


def test_initial_input_nan_and_wrong_length():
    with pytest.raises(ValidationError, match="u0 contains NaN"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, u0=[np.nan, 1.0])
    with pytest.raises(ValidationError, match="u0 contains NaN or infinite"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, u0=[np.inf, 1.0])
    with pytest.raises(DimensionError, match="u0 must have length 2, got 3"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, u0=[1.0, 1.0, 1.0])


def test_reset_validates_its_initial_input_too():
    ctrl = make_ctrl()
    with pytest.raises(ValidationError, match="u0 must lie inside"):
        ctrl.reset(u0=[0.0, 0.0])


def test_default_initial_input_is_the_feasible_point_nearest_zero():
    ctrl = MPCController(PLANT, SMALL, ONBOARD_LIMITS)
    np.testing.assert_array_equal(ctrl.u, [0.7, 0.7])


# ----------------------------------------------------------------------------------------------
# backends
# ----------------------------------------------------------------------------------------------
def test_unknown_backend_lists_available_ones():
    with pytest.raises(BackendNotAvailableError) as info:
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, backend="gurobi")
    msg = str(info.value)
    assert "'gurobi'" in msg
    for name in available_backends():
        assert repr(name) in msg
    assert isinstance(info.value, MpcCasadiError)


def test_backend_settings_of_the_wrong_type():
    with pytest.raises(ValidationError, match="must be HildrethSettings, got dict"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, backend_settings={"max_iter": 3})


# ----------------------------------------------------------------------------------------------
# run time: invalid measurements and set-points
# ----------------------------------------------------------------------------------------------
BAD_VALUES = [np.nan, np.inf, -np.inf]


@pytest.mark.parametrize("bad", BAD_VALUES)
@pytest.mark.parametrize("index", [0, 1])
def test_invalid_measurement_hold_policy_predicts_open_loop_and_flags(bad, index):
    ctrl, twin = make_ctrl(), make_ctrl()
    for c in (ctrl, twin):
        warm_up(c)
    n_updates = len(ctrl.backend.updates)
    y = np.array([0.7, 0.01])
    y[index] = bad
    u = ctrl.make_step(y, R)
    # the twin gets exactly the output the observer predicts: zero innovation = open loop
    u_twin = twin.make_step(twin.observer.model.C @ twin.observer.x_hat, R)
    np.testing.assert_allclose(u, u_twin, rtol=0, atol=1e-12)
    rec = ctrl.log[-1]
    assert rec.measurement_ok is False and rec.setpoint_ok is True
    assert ctrl.counters.invalid_measurement == 1
    assert len(ctrl.backend.updates) == n_updates + 1
    assert_all_vectors_finite(ctrl.backend)
    # the next valid measurement is used normally
    ctrl.make_step([0.7, 0.01], R)
    assert ctrl.log[-1].measurement_ok and ctrl.counters.invalid_measurement == 1


@pytest.mark.parametrize("bad", BAD_VALUES)
def test_invalid_setpoint_hold_policy_reuses_last_valid_setpoint(bad):
    ctrl, twin = make_ctrl(), make_ctrl()
    for c in (ctrl, twin):
        warm_up(c)
    u = ctrl.make_step([0.5, 0.0], [bad, 0.0])
    u_twin = twin.make_step([0.5, 0.0], R)
    np.testing.assert_allclose(u, u_twin, rtol=0, atol=1e-12)
    rec = ctrl.log[-1]
    assert rec.setpoint_ok is False and rec.measurement_ok is True
    assert ctrl.counters.invalid_setpoint == 1
    np.testing.assert_allclose(ctrl.backend.updates[-1]["q"], twin.backend.updates[-1]["q"])
    assert_all_vectors_finite(ctrl.backend)


def test_invalid_setpoint_before_any_valid_one_holds_without_solving():
    ctrl = make_ctrl()
    u = ctrl.make_step([0.0, 0.0], [np.nan, 0.0])
    assert ctrl.backend.solves == 0 and ctrl.backend.updates == []
    np.testing.assert_array_equal(u, [2.4, 2.6])
    rec = ctrl.log[-1]
    assert rec.source == "hold" and rec.status is SolverStatus.INVALID_INPUT
    assert ctrl.counters.hold == 1 and ctrl.counters.statuses == {"invalid_input": 1}


@pytest.mark.parametrize("which", ["y", "r"])
@pytest.mark.parametrize("bad", BAD_VALUES)
def test_raise_policy_raises_before_touching_any_state(which, bad):
    ctrl, twin = make_ctrl("raise"), make_ctrl("raise")
    for c in (ctrl, twin):
        warm_up(c)
    vec = np.array([0.5, 0.0])
    vec[0] = bad
    y, r = (vec, R) if which == "y" else (np.array([0.5, 0.0]), vec)
    n_solves, n_log = ctrl.backend.solves, len(ctrl.log)
    with pytest.raises(ValidationError, match=rf"{which} contains NaN or infinite entries"):
        ctrl.make_step(y, r)
    assert ctrl.backend.solves == n_solves and len(ctrl.log) == n_log
    # nothing changed: the next valid step is the same as the twin's
    np.testing.assert_allclose(ctrl.make_step([0.5, 0.0], R), twin.make_step([0.5, 0.0], R))


@pytest.mark.parametrize("policy", ["hold", "raise"])
@pytest.mark.parametrize("bad", [[1.0], [1.0, 0.0, 0.0], 1.0, None, [[1.0, 0.0], [0.0, 1.0]], []])
@pytest.mark.parametrize("which", ["y", "r"])
def test_wrong_shape_is_always_a_dimension_error(policy, bad, which):
    ctrl, twin = make_ctrl(policy), make_ctrl(policy)
    for c in (ctrl, twin):
        warm_up(c)
    n_solves = ctrl.backend.solves
    y, r = (bad, R) if which == "y" else ([0.5, 0.0], bad)
    with pytest.raises(DimensionError, match=rf"{which} must be a vector of length 2"):
        ctrl.make_step(y, r)
    assert ctrl.backend.solves == n_solves
    assert ctrl.counters.invalid_measurement == 0 and ctrl.counters.invalid_setpoint == 0
    np.testing.assert_allclose(ctrl.make_step([0.5, 0.0], R), twin.make_step([0.5, 0.0], R))


def test_column_vector_measurement_is_accepted():
    ctrl, twin = make_ctrl(), make_ctrl()
    u = ctrl.make_step(np.array([[0.5], [0.0]]), R.reshape(2, 1))
    np.testing.assert_allclose(u, twin.make_step([0.5, 0.0], R))


@pytest.mark.parametrize("bad", [["a", "b"], [1j, 0.0], [object(), 1.0]])
def test_non_numeric_measurement_is_a_typed_error(bad):
    ctrl = make_ctrl()
    with pytest.raises(MpcCasadiError, match="y"):
        ctrl.make_step(bad, R)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize("paper", [True, False], ids=["onboard-hildreth", "accurate-hildreth"])
@pytest.mark.parametrize("y_bad", [[-1e308, 1e308], [1e200, 0.0], [-1e12, 0.0]])
def test_huge_finite_measurement_neither_raises_nor_bricks_the_controller(paper, y_bad):
    ctrl = make_ctrl(settings=HildrethSettings.paper() if paper else HildrethSettings())
    warm_up(ctrl)
    u = ctrl.make_step(y_bad, R)
    assert np.all(np.isfinite(u))
    for _ in range(20):
        u = ctrl.make_step([0.5, 0.0], R)
    assert_all_vectors_finite(ctrl.backend)
    assert ctrl.log[-1].source == "qp", [rec.source for rec in ctrl.log[-20:]]
    assert np.max(np.abs(ctrl.observer.x_hat)) < 1e3


def test_no_move_before_the_first_valid_measurement():
    ctrl = make_ctrl()
    for _ in range(5):
        u = ctrl.make_step([np.nan, np.nan], [2.0, 0.0])
        np.testing.assert_array_equal(u, [2.4, 2.6])
    assert ctrl.backend.solves == 0
    assert all(rec.source == "hold" for rec in ctrl.log)


# ----------------------------------------------------------------------------------------------
# the measurement plausibility gate (FallbackSettings.max_innovation)
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan])
def test_innovation_gate_must_be_positive(bad):
    with pytest.raises(ValidationError, match="max_innovation must be > 0"):
        FallbackSettings(max_innovation=bad)


def gated_ctrl(gate: float, init_samples: int = 1, **fallback: float) -> MPCController:
    ctrl = MPCController(
        PLANT, SMALL, ONBOARD_LIMITS, u0=[2.4, 2.6],
        fallback=FallbackSettings(max_innovation=gate, init_samples=init_samples, **fallback),
    )
    ctrl.backend = SpyBackend(ctrl.formulation.template(), HildrethSettings())
    return ctrl


def test_gated_measurement_is_treated_like_a_dropout():
    ctrl, twin = gated_ctrl(0.5), gated_ctrl(0.5)
    for c in (ctrl, twin):
        warm_up(c)
    y_pred = ctrl.observer.model.C @ ctrl.observer.x_hat
    u = ctrl.make_step(y_pred + np.array([0.6, 0.0]), R)  # 0.6 m from the prediction: gated
    u_twin = twin.make_step([np.nan, np.nan], R)  # a dropout
    np.testing.assert_allclose(u, u_twin, rtol=0, atol=1e-12)
    assert ctrl.log[-1].measurement_ok is False and ctrl.counters.invalid_measurement == 1
    # just inside the gate: used
    y_pred = ctrl.observer.model.C @ ctrl.observer.x_hat
    ctrl.make_step(y_pred + np.array([0.4, 0.0]), R)
    assert ctrl.log[-1].measurement_ok is True


def test_gate_disabled_with_inf():
    # the plausibility range of earlier releases (±1e6) set explicitly: the derived default
    # range rejects 1e6 (test_derived_range_rejects_an_absurd_reading)
    ctrl = gated_ctrl(np.inf, output_min=-1e6, output_max=1e6)
    warm_up(ctrl)
    ctrl.make_step([1e6, 0.0], R)
    assert ctrl.log[-1].measurement_ok is True


def test_derived_range_rejects_an_absurd_reading():
    ctrl = gated_ctrl(np.inf)
    warm_up(ctrl)
    ctrl.make_step([1e6, 0.0], R)
    assert ctrl.log[-1].measurement_ok is False


def at_rest(ctrl: MPCController, n: int = 30) -> None:
    for _ in range(n):
        ctrl.make_step([0.0, 0.0], [0.0, 0.0])


def test_gate_reacquires_a_persistent_consistent_measurement():
    ctrl = gated_ctrl(0.5)
    at_rest(ctrl)
    for _ in range(50):  # the output really is 2 m away from the estimate, every sample says so
        ctrl.make_step([2.0, 0.0], [0.0, 0.0])
    assert ctrl.log[-1].measurement_ok is True
    y_hat = ctrl.observer.model.C @ ctrl.observer.x_hat
    assert abs(y_hat[0] - 2.0) < 0.5


def test_gate_still_rejects_an_isolated_spike_after_rest():
    ctrl = gated_ctrl(0.5)
    at_rest(ctrl)
    ctrl.make_step([2.0, 0.0], [0.0, 0.0])
    assert ctrl.log[-1].measurement_ok is False
    for _ in range(5):
        ctrl.make_step([0.0, 0.0], [0.0, 0.0])
        assert ctrl.log[-1].measurement_ok is True


def test_first_measurement_further_than_the_gate_from_zero_initialises_the_observer():
    ctrl = gated_ctrl(0.5)
    for _ in range(20):  # e.g. the vehicle restarted at 2 m depth
        ctrl.make_step([2.0, 0.0], [2.0, 0.0])
    assert ctrl.observer.initialized
    assert ctrl.log[-1].source == "qp"


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_glitch_as_first_sample_does_not_poison_the_estimate():
    """With init_samples=3 the observer starts only on three agreeing samples."""
    ctrl = gated_ctrl(1e3, init_samples=3)
    ctrl.make_step([8e94, 8e94], R)
    for _ in range(3):
        ctrl.make_step([0.5, 0.0], R)
    assert np.max(np.abs(ctrl.observer.x_hat)) < 1e3
    assert ctrl.log[-1].source == "qp" and ctrl.log[-1].measurement_ok


def test_per_output_fallback_setting_of_wrong_length_is_a_dimension_error():
    with pytest.raises(DimensionError, match="max_innovation"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, u0=[2.4, 2.6],
                      fallback=FallbackSettings(max_innovation=[1.0, 2.0, 3.0]))
    with pytest.raises(DimensionError, match="setpoint_max"):
        MPCController(PLANT, SMALL, ONBOARD_LIMITS, u0=[2.4, 2.6],
                      fallback=FallbackSettings(setpoint_max=[1.0, 2.0, 3.0]))


def test_renamed_settings_warn_and_keep_working():
    from mpc_casadi.nmpc import NMPCSettings

    with pytest.warns(DeprecationWarning, match="use du_weight"):
        old = MPCSettings(Np=10, Nc=2, input_weight=3.0)
    assert old == MPCSettings(Np=10, Nc=2, du_weight=3.0)
    with pytest.warns(DeprecationWarning, match=r"\.du_weight"):
        assert old.input_weight == 3.0
    with pytest.raises(ValidationError, match="not both"):
        MPCSettings(Np=10, Nc=2, input_weight=3.0, du_weight=2.0)
    with pytest.warns(DeprecationWarning, match="use Np"):
        nm = NMPCSettings(N=12, dt=0.1)
    assert nm == NMPCSettings(Np=12, dt=0.1)
    with pytest.warns(DeprecationWarning, match=r"\.Np"):
        assert nm.N == 12
    with pytest.raises(ValidationError, match="needs the prediction horizon Np"):
        NMPCSettings(dt=0.1)
