"""Delphin2 AUV depth/pitch models (Steenson et al., eqs. 1–6), actuator map and hover trim.

Conventions: Z depth positive down, vertical thrust positive down, pitch θ positive nose-up,
front thruster arm xT0 < 0 (so positive front thrust pitches the nose down), net buoyancy
B = −5 N (upward) in the depth equation.

Slips of the paper fixed here: eq. (3) divides by I, the heave mass M is meant; eq. (6) is read as
6 states (Z, Ż, θ, θ̇, T0act, T1act) and 2 inputs (T0demand, T1demand).

The paper's claim that cos θ ≈ 1 errs by at most 6 % within ±20° is measured by
:func:`cos_approximation_error`: 1 − cos 20° = 6.03 % of the approximated vertical thrust
(6.42 % if referred to the true vertical thrust T cos θ).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.model import Model
from mpc_casadi.core.validation import one_of
from mpc_casadi.delphin2.parameters import Delphin2Parameters

__all__ = [
    "LINEAR_VARIANTS",
    "cos_approximation_error",
    "delphin2_controller_model",
    "delphin2_linear",
    "delphin2_model",
    "hover_trim",
    "max_thrust",
    "rpm_to_thrust",
    "surface_projection",
    "thrust_to_rpm",
]

#: Allowed values of ``variant`` in :func:`delphin2_linear`.
LINEAR_VARIANTS: tuple[str, ...] = ("exact", "paper")

_STATE_NAMES = ("Z", "Zdot", "theta", "thetadot", "T0act", "T1act")
_STATE_UNITS = ("m", "m/s", "rad", "rad/s", "N", "N")
_INPUT_NAMES = ("T0demand", "T1demand")
_OUTPUT_NAMES = ("Z", "theta")
_OUTPUT_UNITS = ("m", "rad")


def _params(params: Delphin2Parameters | None) -> Delphin2Parameters:
    if params is None:
        return Delphin2Parameters()
    if not isinstance(params, Delphin2Parameters):
        raise ValidationError(
            f"params must be a Delphin2Parameters instance or None, got {type(params).__name__}"
        )
    return params


def _check_bool(value: Any, name: str) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValidationError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def _build(
    p: Delphin2Parameters,
    thruster_lag: bool,
    *,
    controller: bool,
    plant_damping: bool = False,
) -> Model:
    """Assemble the plant (``controller=False``) or the paper's controller model."""
    nx = 6 if thruster_lag else 4
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 2)
    z_dot, theta, theta_dot = x[1], x[2], x[3]
    t0, t1 = (x[4], x[5]) if thruster_lag else (u[0], u[1])
    if controller:
        # Paper's controller model: cos θ → 1, quadratic drags → linear k_d Ż, k_p θ̇.
        heave_force = t0 + t1 + p.B - p.k_d * z_dot
        pitch_moment = t0 * p.xT0 + t1 * p.xT1 - p.G * ca.sin(theta) - p.k_p * theta_dot
    else:
        # Eqs. (1) and (3) (with 1/M), drag signed by the velocity: c Ż|Ż|.
        heave_force = (t0 + t1) * ca.cos(theta) + p.B - p.c_z * z_dot * ca.fabs(z_dot)
        pitch_moment = (
            t0 * p.xT0 + t1 * p.xT1 - p.G * ca.sin(theta)
            - p.c_theta * theta_dot * ca.fabs(theta_dot)
        )
        if plant_damping:
            heave_force = heave_force - p.d_z_plant * z_dot
            pitch_moment = pitch_moment - p.d_theta_plant * theta_dot
    rhs = [z_dot, heave_force / p.M, theta_dot, pitch_moment / p.I]
    if thruster_lag:
        rhs += [(u[0] - x[4]) / p.T_T, (u[1] - x[5]) / p.T_T]
    kind = "controller" if controller else "plant"
    return Model(
        x=x,
        u=u,
        rhs=ca.vertcat(*rhs),
        y=ca.vertcat(x[0], x[2]),
        name=f"delphin2_{kind}{'' if thruster_lag else '_nolag'}",
        state_names=_STATE_NAMES[:nx],
        input_names=_INPUT_NAMES,
        output_names=_OUTPUT_NAMES,
        state_units=_STATE_UNITS[:nx],
        input_units=("N", "N"),
        output_units=_OUTPUT_UNITS,
    )


def delphin2_model(
    params: Delphin2Parameters | None = None,
    *,
    thruster_lag: bool = True,
    plant_damping: bool = False,
) -> Model:
    """Nonlinear Delphin2 depth/pitch plant, eqs. (1)–(4) of the paper (1/M in heave).

    ``M Z̈ = (T0 + T1) cos θ + B − c_z Ż|Ż| [− d_z Ż]`` and
    ``I θ̈ = T0 xT0 + T1 xT1 − BG m g sin θ − c_θ θ̇|θ̇| [− d_θ θ̇]``, with the thruster lag
    ``Ṫact = (Tdemand − Tact) / T_T``.

    Parameters
    ----------
    params
        Vehicle parameters; defaults to :class:`Delphin2Parameters()`.
    thruster_lag
        With lag: 6 states (Z, Ż, θ, θ̇, T0act, T1act). Without: 4 states (Z, Ż, θ, θ̇) and the
        inputs act directly as thrust.
    plant_damping
        Add the plant simulator's extra linear damping (``d_z_plant``, ``d_theta_plant``).

    Returns
    -------
    Model
        Inputs (T0demand, T1demand) [N], outputs (Z, θ) [m, rad].

    """
    return _build(
        _params(params), _check_bool(thruster_lag, "thruster_lag"),
        controller=False, plant_damping=_check_bool(plant_damping, "plant_damping"),
    )


def delphin2_controller_model(
    params: Delphin2Parameters | None = None, *, thruster_lag: bool = True
) -> Model:
    """Build the paper's controller model: eqs. (1)–(4), cos θ = 1, linear damping k_d, k_p.

    Its Jacobian at the hover trim is eq. (6) (see :func:`delphin2_linear` with
    ``variant="paper"``). ``sin θ`` is kept, so the model is still (mildly) nonlinear.

    Parameters
    ----------
    params
        Vehicle parameters; defaults to :class:`Delphin2Parameters()`.
    thruster_lag
        6 states with first-order thruster lag, or the 4-state model flown onboard.

    Returns
    -------
    Model
        Same states, inputs and outputs as :func:`delphin2_model`.

    """
    return _build(_params(params), _check_bool(thruster_lag, "thruster_lag"), controller=True)


def _trim(model: Model, p: Delphin2Parameters, depth: float) -> tuple[np.ndarray, np.ndarray]:
    nx = model.nx
    share = -p.B / 2.0  # initial guess only: half the buoyancy on each thruster
    x_guess = np.zeros(nx)
    x_guess[0] = depth
    if nx == 6:
        x_guess[4:] = share
    free_states = (4, 5) if nx == 6 else ()
    return model.trim(x_guess, [share, share], free_states=free_states, free_inputs=(0, 1))


def hover_trim(
    params: Delphin2Parameters | None = None,
    thruster_lag: bool = True,
    *,
    depth: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Hover equilibrium at θ = 0, Ż = θ̇ = 0, solved with :meth:`Model.trim`.

    The thrusts balance the buoyancy and cancel each other's moment:
    T0 = −B xT1/(xT1 − xT0), T1 = B xT0/(xT1 − xT0) (≈ 2.356 N front, 2.644 N rear).

    Parameters
    ----------
    params
        Vehicle parameters; defaults to :class:`Delphin2Parameters()`.
    thruster_lag
        Trim the 6-state model (actual thrusts equal the demands) or the 4-state one.
    depth
        Depth at which to hover [m] (the equilibrium does not depend on it).

    Returns
    -------
    x_trim, u_trim
        States (6 or 4) and thrust demands (2) [N].

    Raises
    ------
    MpcCasadiError
        If the root-finder does not reach an equilibrium to 1e-9.

    """
    p = _params(params)
    model = delphin2_model(p, thruster_lag=thruster_lag)
    return _trim(model, p, float(depth))


def delphin2_linear(
    params: Delphin2Parameters | None = None,
    *,
    variant: str = "exact",
    thruster_lag: bool = True,
) -> LinearModel:
    """Continuous linear Delphin2 model about the hover trim, from CasADi Jacobians.

    Parameters
    ----------
    params
        Vehicle parameters; defaults to :class:`Delphin2Parameters()`.
    variant
        ``"exact"``: Jacobian of the nonlinear plant :func:`delphin2_model` at its hover trim
        (quadratic drag has zero slope at zero velocity, so no damping appears).
        ``"paper"``: Jacobian of :func:`delphin2_controller_model` at its hover trim, i.e. the
        paper's eq. (6) (cos θ = 1, linear damping k_d, k_p).
    thruster_lag
        6 states (Z, Ż, θ, θ̇, T0act, T1act) or the 4-state model without lag used onboard.

    Returns
    -------
    LinearModel
        Continuous (``dt=None``) deviation model δẋ = A δx + B δu, δy = C δx.

    Raises
    ------
    ValidationError
        If ``variant`` is not one of :data:`LINEAR_VARIANTS`.

    """
    one_of(variant, "variant", LINEAR_VARIANTS)
    p = _params(params)
    lag = _check_bool(thruster_lag, "thruster_lag")
    model = _build(p, lag, controller=(variant == "paper"))
    x0, u0 = _trim(model, p, 0.0)
    return model.linearize(x0, u0)


def _thrust_rpm_scale(p: Delphin2Parameters) -> float:
    # rpm demand per unit sqrt(T): speed_factor · 60 / sqrt(ρ K_T D⁴)
    return p.speed_factor * 60.0 / float(np.sqrt(p.thrust_coefficient))


def _ret(arr: np.ndarray, scalar: bool) -> np.ndarray | float:
    return float(arr) if scalar else arr


def thrust_to_rpm(T: Any, params: Delphin2Parameters | None = None) -> np.ndarray | float:
    """Thruster speed demand for a thrust, eq. (5) with the empirical speed factor.

    ``n = sqrt(T / (ρ K_T D⁴))`` [rev/s], ``rpm = speed_factor · 60 · n`` clipped to
    ``[0, rpm_max]``; negative thrust gives 0 rpm (the vertical thrusters only push down).

    Parameters
    ----------
    T
        Thrust demand(s) [N], scalar or array.
    params
        Vehicle parameters; defaults to :class:`Delphin2Parameters()`.

    Returns
    -------
    float or numpy.ndarray
        Speed demand [rpm], same shape as ``T``.

    Raises
    ------
    ValidationError
        If ``T`` contains NaN.

    """
    p = _params(params)
    arr = np.asarray(T, dtype=float)
    if np.any(np.isnan(arr)):
        raise ValidationError("T contains NaN entries")
    rpm = _thrust_rpm_scale(p) * np.sqrt(np.clip(arr, 0.0, None))
    return _ret(np.clip(rpm, 0.0, p.rpm_max), arr.ndim == 0)


def rpm_to_thrust(rpm: Any, params: Delphin2Parameters | None = None) -> np.ndarray | float:
    """Thrust produced by a speed demand: the inverse of :func:`thrust_to_rpm`.

    ``T = ρ K_T D⁴ (rpm / (60 · speed_factor))²`` with ``rpm`` first clipped to
    ``[0, rpm_max]`` (the motor does not reverse, nor exceed its limit).

    Parameters
    ----------
    rpm
        Speed demand(s) [rpm], scalar or array.
    params
        Vehicle parameters; defaults to :class:`Delphin2Parameters()`.

    Returns
    -------
    float or numpy.ndarray
        Thrust [N], same shape as ``rpm``.

    Raises
    ------
    ValidationError
        If ``rpm`` contains NaN.

    """
    p = _params(params)
    arr = np.asarray(rpm, dtype=float)
    if np.any(np.isnan(arr)):
        raise ValidationError("rpm contains NaN entries")
    thrust = (np.clip(arr, 0.0, p.rpm_max) / _thrust_rpm_scale(p)) ** 2
    return _ret(thrust, arr.ndim == 0)


def max_thrust(params: Delphin2Parameters | None = None) -> float:
    """Thrust at the speed-demand limit ``rpm_max`` [N] (≈ 12.7 N for the defaults).

    Parameters
    ----------
    params
        Vehicle parameters; defaults to :class:`Delphin2Parameters()`.

    Returns
    -------
    float
        Maximum thrust of one vertical thruster [N].

    """
    p = _params(params)
    return float(rpm_to_thrust(p.rpm_max, p))


def surface_projection(x: Any) -> np.ndarray:
    """Project a state onto the water: the vehicle cannot rise above the surface Z = 0.

    If Z < 0, set Z = 0 and Ż = max(Ż, 0). Meant for the simulator after each integration
    sub-step. Works on one state vector or on a stack of them (last axis = states).

    Parameters
    ----------
    x
        State(s) with Z first and Ż second (4- or 6-state Delphin2 models).

    Returns
    -------
    numpy.ndarray
        A projected copy of ``x``.

    Raises
    ------
    DimensionError
        If the last axis has fewer than 2 entries.

    """
    out = np.array(x, dtype=float, copy=True)
    if out.ndim == 0 or out.shape[-1] < 2:
        raise DimensionError(
            f"x must have at least 2 states (Z, Ż) on its last axis, got shape {out.shape}"
        )
    above = out[..., 0] < 0.0
    out[..., 0] = np.where(above, 0.0, out[..., 0])
    out[..., 1] = np.where(above, np.maximum(out[..., 1], 0.0), out[..., 1])
    return out


def cos_approximation_error(max_pitch_deg: float = 20.0) -> float:
    """Worst relative error of the vertical thrust term when cos θ is replaced by 1.

    Measures ``max |1 − cos θ|`` over ``θ ∈ [−max_pitch_deg, max_pitch_deg]`` on a dense grid
    (including the end points): the error of ``T cos θ ≈ T`` relative to ``T``. The paper claims
    at most 6 % within ±20°; the measured value is 0.0603 (6.03 %). Referred to the true vertical
    thrust ``T cos θ`` it would be ``1/cos θ − 1`` = 6.42 %.

    Parameters
    ----------
    max_pitch_deg
        Half-width of the pitch range [deg], in [0, 180].

    Returns
    -------
    float
        The maximum relative error (a fraction, 0.0603 at 20°).

    Raises
    ------
    ValidationError
        If ``max_pitch_deg`` is not a number in [0, 180].

    """
    try:
        a = float(max_pitch_deg)
    except (TypeError, ValueError):
        raise ValidationError(f"max_pitch_deg must be a number, got {max_pitch_deg!r}") from None
    if not (np.isfinite(a) and 0.0 <= a <= 180.0):
        raise ValidationError(f"max_pitch_deg must be in [0, 180], got {max_pitch_deg!r}")
    theta = np.deg2rad(np.linspace(-a, a, 4001))
    return float(np.max(np.abs(1.0 - np.cos(theta))))
