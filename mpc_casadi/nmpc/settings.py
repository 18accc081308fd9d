"""Horizons, weights and solver choice of the nonlinear MPC (frozen, self-validating)."""

from __future__ import annotations

from dataclasses import InitVar, dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.deprecation import add_renamed_property, resolve_renamed
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import one_of, positive_float, positive_int, to_float_array

NMPC_SOLVERS = ("rti", "sqp", "ipopt")
NMPC_FORMULATIONS = ("condensed", "sparse", "structured", "auto")
INTEGRATORS = ("rk4", "cvodes", "idas", "collocation")


@dataclass(frozen=True)
class NMPCSettings:
    r"""Tuning of :class:`~mpc_casadi.nmpc.NMPCController`.

    The optimal control problem is, with the augmented state ``z = [x; d]``,

    .. math::
        \\min \\tfrac12 \\sum_{i=1}^{N} \\big(‖y_i − r‖^2_{Q_i} + ‖x_i − x_{ref}‖^2_{W_x}\\big)
        + \\tfrac12 \\sum_{i=0}^{N-1} ‖u_i − u_{ref}‖^2_{W_u}
        + \\tfrac12 \\sum_{j=0}^{N_c-1} ‖u_j − u_{j-1}‖^2_{\\bar R}

    over ``N = Np`` shooting intervals of ``shooting_dt`` (``y_i = g(x_i) + d`` for an output
    disturbance), ``u_{-1}`` the input applied last, inputs held after ``Nc`` moves, and
    ``Q_N = Q + terminal_weight``. With ``shooting_dt = dt`` and a linear model this is exactly the
    linear :class:`~mpc_casadi.MPCController`'s problem with the same ``Np``, ``Nc``,
    ``output_weight`` and ``du_weight`` (one vocabulary for both controllers).

    Parameters
    ----------
    Np
        Prediction horizon: the number of shooting intervals (deprecated name: ``N``).
    dt
        Control period [s].
    Nc
        Control horizon: the number of free input moves (inputs held after them); None: ``Np``.
    shooting_dt
        Length of one shooting interval [s], an integer multiple of ``dt`` (None: ``dt``).
        With a coarser grid, the rate limit of moves after the first is ``m·du_max``
        (``m = shooting_dt/dt`` control periods between them).
    substeps
        RK4 steps per shooting interval (continuous models).
    integrator
        ``"rk4"`` (fixed-step, default) or a CasADi integrator plugin (``"cvodes"``, ``"idas"``,
        ``"collocation"``) for each interval.
    output_weight
        Q on ``y − r``: scalar or one weight per output, ≥ 0.
    du_weight
        R̄ on the input increments Δu (as ``MPCSettings.du_weight``): scalar or per input, ≥ 0.
    input_weight
        W_u on ``u − input_ref``: scalar or per input, ≥ 0.
    input_ref
        u_ref: scalar or per input.
    state_weight
        W_x on ``x − state_ref``: scalar or per state, ≥ 0 (e.g. to damp a velocity).
    state_ref
        x_ref: scalar or per state.
    terminal_weight
        Extra output weight at the last node (None: none).
    solver
        ``"rti"`` (one QP per step, prepared before the measurement), ``"sqp"`` (Gauss–Newton
        SQP to convergence) or ``"ipopt"`` (the full NLP through CasADi ``nlpsol``).
    formulation
        QP subproblem form: ``"condensed"`` (inputs only, dense), ``"sparse"`` (states too,
        one block of equalities), ``"structured"`` (the multiple-shooting QP in stage
        structure, sparse throughout, built by one CasADi function per step and solved by a
        Riccati solver, ``backend="hpipm"``, or any backend with sparse data; see
        :mod:`mpc_casadi.nmpc.structured`) or ``"auto"``, the default: chosen by size,
        structured when :func:`~mpc_casadi.nmpc.structured.auto_formulation` says so (many
        free moves: ``Nc·nu > 10·(nz + nu)`` with HPIPM's direct path, ``15·(nz + nu)``
        otherwise) and the backend is HPIPM, not given, or takes sparse data; condensed
        otherwise, and always with model parameters, soft output limits or the general OCP
        (costs, nonlinear constraints, scaling, scenario trees), which build condensed QPs
        unless ``"sparse"`` is asked for.
    max_iter, tol
        SQP iteration limit and step tolerance ``‖Δw‖∞ ≤ tol`` (also IPOPT's ``tol``).
    constrained_moves
        How many of the Nc moves carry the input constraints (None: all).
    compile
        Compile the CasADi functions with the system C compiler (pure CasADi if that fails).
    ipopt_options
        Extra options for IPOPT (``solver="ipopt"``), e.g. ``{"ipopt.max_iter": 100}``.

    """

    Np: Any = None
    dt: Any = None
    Nc: int | None = None
    shooting_dt: float | None = None
    substeps: int = 1
    integrator: str = "rk4"
    output_weight: Any = 1.0
    du_weight: Any = 1.0
    input_weight: Any = 0.0
    input_ref: Any = 0.0
    state_weight: Any = 0.0
    state_ref: Any = 0.0
    terminal_weight: Any = None
    solver: str = "rti"
    formulation: str = "auto"
    max_iter: int = 20
    tol: float = 1e-8
    constrained_moves: int | None = None
    compile: bool = False
    ipopt_options: Any = None
    N: InitVar[Any] = None

    def __post_init__(self, N: Any) -> None:
        if N is not None:
            object.__setattr__(self, "Np", resolve_renamed("NMPCSettings", "N", "Np", N, self.Np))
        if self.Np is None:
            raise ValidationError("NMPCSettings needs the prediction horizon Np")
        if self.dt is None:
            raise ValidationError("NMPCSettings needs the control period dt [s]")
        positive_int(self.Np, "Np")
        object.__setattr__(self, "dt", positive_float(self.dt, "dt"))
        if self.Nc is None:
            object.__setattr__(self, "Nc", self.Np)
        positive_int(self.Nc, "Nc")
        if self.Nc > self.Np:
            raise ValidationError(f"Nc must be ≤ Np, got Nc={self.Nc} > Np={self.Np}")
        if self.shooting_dt is None:
            object.__setattr__(self, "shooting_dt", self.dt)
        sdt = positive_float(self.shooting_dt, "shooting_dt")
        ratio = sdt / self.dt
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ValidationError(
                f"shooting_dt must be an integer multiple of dt={self.dt}, got {self.shooting_dt}"
            )
        object.__setattr__(self, "shooting_dt", sdt)
        positive_int(self.substeps, "substeps")
        one_of(self.integrator, "integrator", INTEGRATORS)
        one_of(self.solver, "solver", NMPC_SOLVERS)
        one_of(self.formulation, "formulation", NMPC_FORMULATIONS)
        positive_int(self.max_iter, "max_iter")
        positive_float(self.tol, "tol")
        if self.constrained_moves is not None:
            positive_int(self.constrained_moves, "constrained_moves")
            if self.constrained_moves > self.Nc:
                raise ValidationError(
                    f"constrained_moves must be ≤ Nc={self.Nc}, got {self.constrained_moves}"
                )
        if not isinstance(self.compile, (bool, np.bool_)):
            raise ValidationError(f"compile must be True or False, got {self.compile!r}")
        for name in ("output_weight", "du_weight", "input_weight", "state_weight"):
            _weights(getattr(self, name), name)
        if self.terminal_weight is not None:
            _weights(self.terminal_weight, "terminal_weight")
        for name in ("input_ref", "state_ref"):
            arr = np.atleast_1d(to_float_array(getattr(self, name), name))
            if arr.ndim != 1 or not np.all(np.isfinite(arr)):
                raise ValidationError(f"{name} must be finite, scalar or a vector, got "
                                      f"{getattr(self, name)!r}")
        if self.ipopt_options is not None and not isinstance(self.ipopt_options, dict):
            raise ValidationError(
                f"ipopt_options must be a dict or None, got {type(self.ipopt_options).__name__}"
            )

    @property
    def steps_per_interval(self) -> int:
        """Control periods per shooting interval, ``m = shooting_dt / dt``."""
        return round(self.shooting_dt / self.dt)

    @property
    def n_constrained(self) -> int:
        """Number of moves that carry the input constraints."""
        return self.Nc if self.constrained_moves is None else self.constrained_moves

    def vector(self, name: str, n: int, what: str) -> np.ndarray:
        """Setting ``name`` as one value per input/output/state (scalars are repeated)."""
        value = getattr(self, name)
        arr = np.atleast_1d(np.asarray(0.0 if value is None else value, dtype=float))
        if arr.shape[0] == 1:
            return np.full(n, arr[0])
        if arr.shape[0] != n:
            raise ValidationError(f"{name} has {arr.shape[0]} entries but the model has {n} {what}")
        return arr.copy()


def _weights(value: Any, name: str) -> np.ndarray:
    arr = np.atleast_1d(to_float_array(value, name))
    if arr.ndim != 1 or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValidationError(f"{name} must be finite and ≥ 0 (scalar or vector), got {value!r}")
    return arr


add_renamed_property(NMPCSettings, "N", "Np")
