"""A continuous-time model built from CasADi symbols, with linearisation and trim."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import DimensionError, MpcCasadiError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.validation import as_vector


@dataclass(frozen=True)
class Model:
    """ẋ = f(x, u), y = g(x) for any CasADi expressions.

    Parameters
    ----------
    x, u
        Column vectors of CasADi symbols (``SX`` or ``MX``): states and inputs.
    rhs
        Expression of the state derivative, same length as ``x``.
    y
        Output expression (a function of ``x`` only, as in the paper's eq. 7).
    name
        Model name.
    state_names, input_names, output_names, state_units, input_units, output_units
        Labels; default ``x0, x1, …``.

    """

    x: Any
    u: Any
    rhs: Any
    y: Any
    name: str = "model"
    state_names: tuple[str, ...] = field(default=())
    input_names: tuple[str, ...] = field(default=())
    output_names: tuple[str, ...] = field(default=())
    state_units: tuple[str, ...] = field(default=())
    input_units: tuple[str, ...] = field(default=())
    output_units: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for attr in ("x", "u", "rhs", "y"):
            val = getattr(self, attr)
            if not isinstance(val, (ca.SX, ca.MX)):
                raise ValidationError(
                    f"{attr} must be a CasADi SX or MX expression, got {type(val).__name__}"
                )
            if val.shape[1] != 1:
                raise DimensionError(f"{attr} must be a column vector, got shape {val.shape}")
        if not (self.x.is_valid_input() and self.u.is_valid_input()):
            raise ValidationError("x and u must be purely symbolic (e.g. ca.SX.sym)")
        if self.rhs.shape[0] != self.x.shape[0]:
            raise DimensionError(
                f"rhs must have {self.x.shape[0]} rows (one per state), got {self.rhs.shape[0]}"
            )
        free = ca.symvar(ca.vertcat(self.rhs, self.y))
        known = {s.name() for s in ca.symvar(ca.vertcat(self.x, self.u))}
        unknown = [s.name() for s in free if s.name() not in known]
        if unknown:
            raise ValidationError(
                f"rhs/y depend on symbols that are neither states nor inputs: {unknown}"
            )
        for attr, size, default in (
            ("state_names", self.nx, "x"),
            ("input_names", self.nu, "u"),
            ("output_names", self.ny, "y"),
            ("state_units", self.nx, "-"),
            ("input_units", self.nu, "-"),
            ("output_units", self.ny, "-"),
        ):
            names = tuple(getattr(self, attr))
            if not names:
                names = (
                    tuple(f"{default}{i}" for i in range(size)) if default != "-" else ("-",) * size
                )
            if len(names) != size:
                raise ValidationError(f"{attr} must have {size} entries, got {len(names)}")
            object.__setattr__(self, attr, names)
        object.__setattr__(
            self,
            "_f",
            ca.Function(f"{self.name}_f", [self.x, self.u], [self.rhs], ["x", "u"], ["xdot"]),
        )
        object.__setattr__(
            self, "_g", ca.Function(f"{self.name}_g", [self.x], [self.y], ["x"], ["y"])
        )

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.x.shape[0])

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return int(self.u.shape[0])

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return int(self.y.shape[0])

    @property
    def f(self) -> ca.Function:
        """CasADi function ``(x, u) -> ẋ``."""
        return self._f  # type: ignore[attr-defined]

    @property
    def g(self) -> ca.Function:
        """CasADi function ``x -> y``."""
        return self._g  # type: ignore[attr-defined]

    def jacobians(self) -> ca.Function:
        """CasADi function ``(x, u) -> (∂f/∂x, ∂f/∂u, ∂g/∂x)``, derived symbolically."""
        return ca.Function(
            f"{self.name}_jac",
            [self.x, self.u],
            [
                ca.jacobian(self.rhs, self.x),
                ca.jacobian(self.rhs, self.u),
                ca.jacobian(self.y, self.x),
            ],
            ["x", "u"],
            ["A", "B", "C"],
        )

    def linearize(self, x0: Any, u0: Any) -> LinearModel:
        """Continuous linear model ẋ ≈ A δx + B δu, δy = C δx about ``(x0, u0)``."""
        x0 = as_vector(x0, "x0", self.nx)
        u0 = as_vector(u0, "u0", self.nu)
        A, B, C = self.jacobians()(x0, u0)
        return LinearModel(
            np.array(A),
            np.array(B),
            np.array(C),
            None,
            self.state_names,
            self.input_names,
            self.output_names,
        )

    def trim(
        self,
        x_guess: Any,
        u_guess: Any,
        *,
        free_states: Sequence[int] = (),
        free_inputs: Sequence[int] | None = None,
        tol: float = 1e-9,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Solve f(x, u) = 0 for the free states and inputs, the others held at their guesses.

        Uses CasADi's Newton root-finder on the system restricted to the non-trivial equations (a
        least-squares IPOPT solve when the system is not square). Returns ``(x_trim, u_trim)``.

        Raises
        ------
        MpcCasadiError
            When no equilibrium is found to ``tol``.

        """
        x_guess = as_vector(x_guess, "x_guess", self.nx)
        u_guess = as_vector(u_guess, "u_guess", self.nu)
        fi = list(range(self.nu)) if free_inputs is None else list(free_inputs)
        fs = list(free_states)
        for idx, n, what in ((fs, self.nx, "free_states"), (fi, self.nu, "free_inputs")):
            if any(not 0 <= i < n for i in idx):
                raise ValidationError(f"{what} indices must be in [0, {n}), got {idx}")
        z = ca.SX.sym("z", len(fs) + len(fi))
        xs = ca.SX(ca.DM(x_guess))
        us = ca.SX(ca.DM(u_guess))
        for k, i in enumerate(fs):
            xs[i] = z[k]
        for k, i in enumerate(fi):
            us[i] = z[len(fs) + k]
        res = self.f(xs, us)
        z0 = np.concatenate([x_guess[fs], u_guess[fi]])
        nlp = {"x": z, "f": ca.sumsqr(res)}
        solver = ca.nlpsol(
            "trim",
            "ipopt",
            nlp,
            {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": 1e-14, "ipopt.sb": "yes"},
        )
        zs = np.array(solver(x0=z0)["x"]).reshape(-1)
        x_t, u_t = x_guess.copy(), u_guess.copy()
        x_t[fs] = zs[: len(fs)]
        u_t[fi] = zs[len(fs) :]
        resid = float(np.max(np.abs(np.array(self.f(x_t, u_t)))))
        if resid > tol:
            raise MpcCasadiError(f"no equilibrium found: max |f(x, u)| = {resid:.3g} > {tol:g}")
        return x_t, u_t

    def output(self, x: Any) -> np.ndarray:
        """Evaluate the output y = g(x)."""
        return np.array(self.g(as_vector(x, "x", self.nx))).reshape(-1)
