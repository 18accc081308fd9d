"""Controller tuning settings as a frozen, self-validating dataclass."""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field
from typing import Any

import numpy as np

from mpc_casadi.core.deprecation import add_renamed_property, resolve_renamed
from mpc_casadi.core.errors import ValidationError
from mpc_casadi.core.validation import check_psd, one_of, positive_int, to_float_array
from mpc_casadi.linear.parameterisation import check_blocks, check_laguerre

FORMULATIONS = ("condensed", "sparse")


@dataclass(frozen=True)
class MPCSettings:
    """Horizons, weights and formulation of a linear MPC controller.

    Parameters
    ----------
    Np, Nc
        Prediction and control horizons in samples, ``Np ≥ Nc ≥ 1``.
    du_weight
        R̄ = blockdiag(diag(r), …) on the input increments Δu: a scalar (the paper's R̄ = r·I) or
        one weight per input, > 0. (Deprecated name: ``input_weight``; in the toolkit's one
        vocabulary ``input_weight`` is the weight on ``u − u_ref``, which Wang's augmented
        formulation does not have.)
    output_weight
        Q̄ = blockdiag(diag(q), …) on the tracking error: a scalar (the paper's Q = I) or one
        weight per output, ≥ 0 and not all zero.
    constrained_moves
        How many of the Nc moves carry the input constraints (None: all of them; the onboard
        Delphin2 controller used 1).
    formulation
        ``"condensed"`` (Wang: ΔU only) or ``"sparse"`` (predicted states as variables too).
    terminal_weight
        Terminal cost ``½ eᵀ P e`` on the augmented state error ``e = [Δx; y − r]`` at ``Np``:
        None (none, the paper's controller), ``"riccati"`` (P from the discrete algebraic Riccati
        equation of the augmented model with the same Q and R̄ — the cost-to-go of the
        unconstrained LQR tail) or a symmetric PSD matrix of the augmented size.
    move_blocks
        Move blocking: block lengths adding up to ``Nc``; the input is held constant inside a
        block (one move per block). None or ``(1,)·Nc`` is the unblocked controller.
    laguerre
        Laguerre parameterisation ``(a, N)`` of ΔU over the Nc moves (Wang 2009, ch. 3): N
        coefficients per input, pole ``0 ≤ a < 1``. ``(0, Nc)`` is the unparameterised
        controller. Exclusive with ``move_blocks``.

    """

    Np: int
    Nc: int
    du_weight: Any = 1.0
    output_weight: Any = 1.0
    constrained_moves: int | None = None
    formulation: str = "condensed"
    terminal_weight: Any = None
    move_blocks: Any = None
    laguerre: Any = None
    _r: np.ndarray = field(init=False, repr=False, compare=False)
    _q: np.ndarray = field(init=False, repr=False, compare=False)
    input_weight: InitVar[Any] = None

    def __post_init__(self, input_weight: Any) -> None:
        if input_weight is not None:  # the default du_weight = 1.0 counts as "not given"
            given = None if np.array_equal(np.asarray(self.du_weight), 1.0) else self.du_weight
            du = resolve_renamed("MPCSettings", "input_weight", "du_weight", input_weight, given)
            object.__setattr__(self, "du_weight", du)
        positive_int(self.Np, "Np")
        positive_int(self.Nc, "Nc")
        if self.Nc > self.Np:
            raise ValidationError(f"Nc must be ≤ Np, got Nc={self.Nc} > Np={self.Np}")
        if self.constrained_moves is not None:
            positive_int(self.constrained_moves, "constrained_moves")
            if self.constrained_moves > self.Nc:
                raise ValidationError(
                    f"constrained_moves must be ≤ Nc={self.Nc}, got {self.constrained_moves}"
                )
        one_of(self.formulation, "formulation", FORMULATIONS)
        r = np.atleast_1d(to_float_array(self.du_weight, "du_weight"))
        q = np.atleast_1d(to_float_array(self.output_weight, "output_weight"))
        if r.ndim != 1 or not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValidationError(
                f"du_weight must be positive (R̄ positive definite), got {self.du_weight!r}"
            )
        if q.ndim != 1 or not np.all(np.isfinite(q)) or np.any(q < 0) or not np.any(q > 0):
            raise ValidationError(
                f"output_weight must be ≥ 0 and not all zero (Q̄ positive semidefinite), "
                f"got {self.output_weight!r}"
            )
        if self.move_blocks is not None and self.laguerre is not None:
            raise ValidationError("move_blocks and laguerre are exclusive: choose one")
        if self.move_blocks is not None:
            object.__setattr__(self, "move_blocks", check_blocks(self.move_blocks, self.Nc))
        if self.laguerre is not None:
            object.__setattr__(self, "laguerre", check_laguerre(self.laguerre, self.Nc))
        tw = self.terminal_weight
        if tw is not None and not (isinstance(tw, str) and tw == "riccati"):
            if isinstance(tw, str):
                raise ValidationError(
                    f"terminal_weight must be None, 'riccati' or a matrix, got {tw!r}"
                )
            mat = np.atleast_2d(to_float_array(tw, "terminal_weight"))
            if not np.all(np.isfinite(mat)):
                raise ValidationError(f"terminal_weight must be finite, got {tw!r}")
            check_psd(mat, "terminal_weight")
            mat = 0.5 * (mat + mat.T)
            mat.setflags(write=False)
            object.__setattr__(self, "terminal_weight", mat)
        object.__setattr__(self, "_r", r)
        object.__setattr__(self, "_q", q)

    @property
    def n_constrained(self) -> int:
        """Number of moves that carry the input constraints."""
        return self.Nc if self.constrained_moves is None else self.constrained_moves

    @property
    def parameterised(self) -> bool:
        """True when ΔU is parameterised (move blocks other than all ones, or Laguerre)."""
        if self.laguerre is not None:
            return True
        return self.move_blocks is not None and any(b != 1 for b in self.move_blocks)

    def move_matrix(self, nu: int) -> np.ndarray | None:
        """T with ΔU = T θ, or None when ΔU is not parameterised (T = I)."""
        from mpc_casadi.linear.parameterisation import blocking_matrix, laguerre_matrix

        if self.laguerre is not None:
            return laguerre_matrix(self.laguerre[0], self.laguerre[1], self.Nc, nu)
        if self.parameterised:
            return blocking_matrix(self.move_blocks, nu)
        return None

    def du_weights(self, nu: int) -> np.ndarray:
        """Per-input Δu weight vector of length ``nu``."""
        return _broadcast(self._r, nu, "du_weight", "inputs")

    def output_weights(self, ny: int) -> np.ndarray:
        """Per-output weight vector of length ``ny``."""
        return _broadcast(self._q, ny, "output_weight", "outputs")


def _broadcast(w: np.ndarray, n: int, name: str, what: str) -> np.ndarray:
    if w.shape[0] == 1:
        return np.full(n, w[0])
    if w.shape[0] != n:
        raise ValidationError(f"{name} has {w.shape[0]} entries but the model has {n} {what}")
    return w


add_renamed_property(MPCSettings, "input_weight", "du_weight")
