"""Input amplitude and rate limits, and their condensed form M ΔU ≤ γ0 + Γ u_prev."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import as_vector, positive_int, to_float_array


@dataclass(frozen=True)
class InputConstraints:
    """Hard limits on the inputs: ``u_min ≤ u ≤ u_max`` and ``du_min ≤ Δu ≤ du_max`` per step.

    Use ``±inf`` for an absent bound. Scalars are broadcast to every input.

    Raises
    ------
    ValidationError
        If bounds are unordered, a rate bound excludes zero (holding the input must always be
        allowed), or a vector has the wrong length.

    """

    u_min: Any
    u_max: Any
    du_min: Any = -np.inf
    du_max: Any = np.inf

    def __post_init__(self) -> None:
        u_min = np.atleast_1d(to_float_array(self.u_min, "u_min"))
        nu = u_min.shape[0]
        for name in ("u_min", "u_max", "du_min", "du_max"):
            object.__setattr__(self, name, as_vector(getattr(self, name), name, nu, allow_inf=True))
        for lo, hi in (("u_min", "u_max"), ("du_min", "du_max")):
            a, b = getattr(self, lo), getattr(self, hi)
            bad = np.flatnonzero(a > b)
            if bad.size:
                raise ValidationError(
                    f"{lo} must be ≤ {hi}; violated for inputs {bad.tolist()}: "
                    f"{lo}={a[bad].tolist()}, {hi}={b[bad].tolist()}"
                )
        if np.any(self.u_min == np.inf) or np.any(self.u_max == -np.inf):
            raise ValidationError(
                f"u_min must be < +inf and u_max > -inf (some finite input must be allowed), "
                f"got u_min={self.u_min.tolist()}, u_max={self.u_max.tolist()}"
            )
        if np.any(self.du_min > 0) or np.any(self.du_max < 0):
            raise ValidationError(
                "rate bounds must satisfy du_min ≤ 0 ≤ du_max (holding the input must be allowed); "
                f"got du_min={self.du_min.tolist()}, du_max={self.du_max.tolist()}"
            )
        if np.any(self.du_min == self.du_max):
            raise ValidationError(
                "rate bounds must leave room to move: du_min < du_max for each input"
            )

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return int(self.u_min.shape[0])

    @classmethod
    def unconstrained(cls, nu: int) -> InputConstraints:
        """No limits at all for ``nu`` inputs."""
        return cls(np.full(nu, -np.inf), np.full(nu, np.inf))

    def broadcast(self, nu: int) -> InputConstraints:
        """Return constraints for ``nu`` inputs; scalar (length-1) limits are repeated."""
        if self.nu == nu:
            return self
        if self.nu != 1:
            raise DimensionError(f"constraints are for {self.nu} inputs but the model has {nu}")
        return InputConstraints(
            *(np.repeat(getattr(self, k), nu) for k in ("u_min", "u_max", "du_min", "du_max"))
        )

    def check_input(self, u: Any, name: str = "u0") -> np.ndarray:
        """Validate that ``u`` lies inside the amplitude bounds and return it."""
        u = as_vector(u, name, self.nu)
        bad = np.flatnonzero((u < self.u_min) | (u > self.u_max))
        if bad.size:
            raise ValidationError(
                f"{name} must lie inside [u_min, u_max]; inputs {bad.tolist()} are outside: "
                f"{name}={u[bad].tolist()}, u_min={self.u_min[bad].tolist()}, "
                f"u_max={self.u_max[bad].tolist()}"
            )
        return u

    def clamp(self, u_prev: np.ndarray, du: np.ndarray) -> np.ndarray:
        """Return the input actually applied: the rate-, then amplitude-limited ``u_prev + du``.

        With ``u_prev`` inside the amplitude bounds and 0 inside the rate bounds, the result obeys
        both limits whatever ``du`` is (NaN entries are treated as "no move").
        """
        du = np.where(np.isfinite(du), du, 0.0) if not np.all(np.isfinite(du)) else du
        du = np.minimum(np.maximum(du, self.du_min), self.du_max)
        return np.minimum(np.maximum(u_prev + du, self.u_min), self.u_max)


@dataclass(frozen=True)
class SoftOutputConstraints:
    """Soft limits ``y_min − ε ≤ y(k+i) ≤ y_max + ε`` on the predicted outputs, i = 1 … horizon.

    One slack ε_j ≥ 0 per constrained output, shared by all its rows, costs
    ``penalty_j·ε_j + ½·quadratic·ε_j²``. The linear (L1) term makes the penalty *exact*: when
    the hard-constrained problem is feasible and ``penalty_j`` exceeds the sum of its rows'
    Lagrange multipliers, the soft problem has the same solution with ε = 0
    (:func:`mpc_casadi.linear.formulation.CondensedFormulation.penalty_check` measures that bound).
    When a disturbance makes the limits unreachable the QP stays feasible (ε > 0) while the
    input limits stay hard. ``quadratic`` > 0 keeps the Hessian positive definite (Hildreth).

    Solver budget (real time). The exact penalty makes the dual badly conditioned (multipliers
    of order ``penalty`` next to the slack's weight ``quadratic``): plain Hildreth sweeps then
    converge very slowly — on a double integrator with a set-point above ``y_max`` (penalty
    1e4) the default ``HildrethSettings()`` hit its 20 000-sweep cap on 95 of 100 steps
    (median ≈ 90 ms per step, one run). Recommended, in this order (measured in
    ``experiments/step_benchmark/hildreth_variants.py``):

    1. ``backend="daqp"`` — DAQP's active-set method solves these QPs exactly in ≤ 9 iterations
       (median controller step ≈ 0.13 ms in that run);
    2. ``backend="hildreth"`` with ``HildrethSettings.fast()`` — finishing on the detected
       active set solved all 100 steps (median 2 sweeps, at most 2048; median step ≈ 0.16 ms);
    3. any Hildreth settings with a bounded budget: ``max_iter`` (sweeps) and
       ``time_limit`` (seconds per solve, e.g. a fraction of the control period). A solve that
       uses up its budget is ``MAX_ITER``/``TIME_LIMIT``, the controller applies its fallback,
       and the step record says so in ``StepRecord.budget_overrun``.

    Parameters
    ----------
    y_min, y_max
        Per-output limits (±inf: none); scalars broadcast only with ``ny`` known, so give vectors.
    penalty
        ρ per output (scalar broadcasts), > 0.
    quadratic
        Small quadratic slack weight, > 0.
    horizon
        Number of predicted samples constrained (None: the whole prediction horizon).

    """

    y_min: Any
    y_max: Any
    penalty: Any = 1e4
    quadratic: float = 1.0
    horizon: int | None = None

    def __post_init__(self) -> None:
        y_min = np.atleast_1d(to_float_array(self.y_min, "y_min"))
        ny = y_min.shape[0]
        object.__setattr__(self, "y_min", as_vector(y_min, "y_min", ny, allow_inf=True))
        object.__setattr__(self, "y_max", as_vector(self.y_max, "y_max", ny, allow_inf=True))
        pen = np.atleast_1d(to_float_array(self.penalty, "penalty"))
        pen = np.full(ny, pen[0]) if pen.shape[0] == 1 else as_vector(pen, "penalty", ny)
        if not np.all(np.isfinite(pen) & (pen > 0)):
            raise ValidationError(
                f"penalty must be finite and > 0 per output, got {self.penalty!r}"
            )
        object.__setattr__(self, "penalty", pen)
        if not (np.isfinite(self.quadratic) and self.quadratic > 0):
            raise ValidationError(f"quadratic must be finite and > 0, got {self.quadratic!r}")
        bad = np.flatnonzero(self.y_min > self.y_max)
        if bad.size:
            raise ValidationError(f"y_min must be ≤ y_max; violated for outputs {bad.tolist()}")
        if self.horizon is not None:
            positive_int(self.horizon, "horizon")

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return int(self.y_min.shape[0])

    @property
    def constrained_outputs(self) -> list[int]:
        """Indices of outputs with at least one finite limit (each gets a slack)."""
        return [
            j for j in range(self.ny) if np.isfinite(self.y_min[j]) or np.isfinite(self.y_max[j])
        ]


@dataclass(frozen=True)
class OutputConstraints:
    """Hard limits ``y_min ≤ y(k+i) ≤ y_max`` on the predicted outputs, i = 1 … horizon.

    The rows are ``Φ_i ΔU ≤ y_max − F_i x`` (state-dependent right-hand sides), so a disturbance
    can make the QP infeasible: the backend then reports ``primal_infeasible`` and the controller
    falls back (shifted plan, then hold) with the input limits still enforced. Use
    :class:`SoftOutputConstraints` (exact L1 penalty) to keep the QP feasible by construction;
    both can be given together (e.g. a hard safety ceiling and a soft operating band).

    Parameters
    ----------
    y_min, y_max
        Per-output limits (±inf: none); give vectors of length ny.
    horizon
        Number of predicted samples constrained (None: the whole prediction horizon).

    """

    y_min: Any
    y_max: Any
    horizon: int | None = None

    def __post_init__(self) -> None:
        y_min = np.atleast_1d(to_float_array(self.y_min, "y_min"))
        ny = y_min.shape[0]
        object.__setattr__(self, "y_min", as_vector(y_min, "y_min", ny, allow_inf=True))
        object.__setattr__(self, "y_max", as_vector(self.y_max, "y_max", ny, allow_inf=True))
        bad = np.flatnonzero(self.y_min > self.y_max)
        if bad.size:
            raise ValidationError(f"y_min must be ≤ y_max; violated for outputs {bad.tolist()}")
        if np.any(self.y_min == np.inf) or np.any(self.y_max == -np.inf):
            raise ValidationError(
                f"y_min must be < +inf and y_max > -inf, got y_min={self.y_min.tolist()}, "
                f"y_max={self.y_max.tolist()}"
            )
        if self.horizon is not None:
            positive_int(self.horizon, "horizon")

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return int(self.y_min.shape[0])


@dataclass(frozen=True)
class CondensedConstraints:
    """Rows ``M z ≤ gamma0 + Gamma u_prev + Gx x`` of the condensed problem.

    Input rows act on the first ``n_moves`` moves of ΔU (``Gx`` is zero there); soft output rows
    depend on the state through ``Gx``. Only rows of finite bounds are kept, so the matrix is
    fixed when the controller is built.
    """

    M: np.ndarray
    gamma0: np.ndarray
    Gamma: np.ndarray
    labels: tuple[str, ...]
    Gx: np.ndarray | None = None

    def gamma(self, u_prev: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """Right-hand side for a given previous input (and state, with soft output rows)."""
        h = self.gamma0 + self.Gamma @ u_prev
        if self.Gx is not None and x is not None:
            h = h + self.Gx @ x
        return h


def condense_input_constraints(
    cons: InputConstraints, Nc: int, n_moves: int
) -> CondensedConstraints:
    """Build the condensed amplitude and rate rows over the first ``n_moves`` of ``Nc`` moves.

    Amplitude: ``u_min ≤ u_prev + Σ_{j≤i} Δu_j ≤ u_max``; rate: ``du_min ≤ Δu_i ≤ du_max``, for
    i < n_moves (the onboard Delphin2 controller used ``n_moves = 1``).
    """
    nu = cons.nu
    if not 1 <= n_moves <= Nc:
        raise ValidationError(f"constrained moves must be in [1, Nc={Nc}], got {n_moves}")
    rows, g0, Gam, labels = [], [], [], []
    n = Nc * nu
    for i in range(n_moves):
        for k in range(nu):
            cum = np.zeros(n)
            cum[[j * nu + k for j in range(i + 1)]] = 1.0
            unit = np.zeros(n)
            unit[i * nu + k] = 1.0
            e_k = np.zeros(nu)
            e_k[k] = 1.0
            for vec, bound, sign, gsign, label in (
                (cum, cons.u_max[k], 1.0, -1.0, f"u{k}[{i}] <= u_max"),
                (cum, cons.u_min[k], -1.0, 1.0, f"u{k}[{i}] >= u_min"),
                (unit, cons.du_max[k], 1.0, 0.0, f"du{k}[{i}] <= du_max"),
                (unit, cons.du_min[k], -1.0, 0.0, f"du{k}[{i}] >= du_min"),
            ):
                if np.isfinite(bound):
                    rows.append(sign * vec)
                    g0.append(sign * bound)
                    Gam.append(gsign * e_k)
                    labels.append(label)
    if not rows:
        return CondensedConstraints(np.zeros((0, n)), np.zeros(0), np.zeros((0, nu)), ())
    return CondensedConstraints(np.array(rows), np.array(g0), np.array(Gam), tuple(labels))


def check_dimensions(cons: InputConstraints, nu: int) -> None:
    """Raise DimensionError when the constraints are for a different number of inputs."""
    if cons.nu != nu:
        raise DimensionError(f"constraints are for {cons.nu} inputs but the model has {nu}")
