"""A continuous-time model built from CasADi symbols and parameters, with linearisation and trim."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import DimensionError, MpcCasadiError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.parameters import parameter_vector
from mpc_casadi.core.validation import as_vector


@dataclass(frozen=True)
class Model:
    """ẋ = f(x, u, p), y = g(x, p) for any CasADi expressions.

    Parameters
    ----------
    x, u
        Column vectors of CasADi symbols (``SX`` or ``MX``): states and inputs.
    rhs
        Expression of the state derivative, same length as ``x``.
    y
        Output expression (a function of ``x`` and the parameters, as in the paper's eq. 7).
    name
        Model name.
    state_names, input_names, output_names, state_units, input_units, output_units
        Labels; default ``x0, x1, …``.
    p
        Column vector of parameter symbols (None: no parameters), e.g. an uncertain
        coefficient or a time-varying signal known ahead (a preview).
    p_nominal
        The parameters' nominal values (required with ``p``): :attr:`f`, :attr:`g`,
        :meth:`linearize` and every consumer that is given no values use them.
    parameter_names
        Labels of the parameters; default ``p0, p1, …``.

    Notes
    -----
    :attr:`f` and :attr:`g` are the model at the nominal parameters (``(x, u) -> ẋ``,
    ``x -> y``); :attr:`f_p` and :attr:`g_p` take the parameters as an extra argument
    (``(x, u, p) -> ẋ``, ``(x, p) -> y``). :meth:`at_parameters` substitutes values and returns a
    model without parameters (e.g. a plant that runs other values than the controller).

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
    p: Any = None
    p_nominal: Any = None
    parameter_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        if self.p is None:
            if self.p_nominal is not None and np.size(self.p_nominal) > 0:
                raise ValidationError("p_nominal was given but the model has no parameters p")
            sym = ca.MX if isinstance(self.x, ca.MX) else ca.SX
            object.__setattr__(self, "p", sym.sym("p", 0))
        for attr in ("x", "u", "rhs", "y", "p"):
            val = getattr(self, attr)
            if not isinstance(val, (ca.SX, ca.MX)):
                raise ValidationError(
                    f"{attr} must be a CasADi SX or MX expression, got {type(val).__name__}"
                )
            if val.shape[1] != 1:
                raise DimensionError(f"{attr} must be a column vector, got shape {val.shape}")
        if not (self.x.is_valid_input() and self.u.is_valid_input()):
            raise ValidationError("x and u must be purely symbolic (e.g. ca.SX.sym)")
        if self.p.shape[0] and not self.p.is_valid_input():
            raise ValidationError("p must be purely symbolic (e.g. ca.SX.sym)")
        if self.p.shape[0] and self.p_nominal is None:
            raise ValidationError(
                f"a model with {self.p.shape[0]} parameters needs their nominal values p_nominal"
            )
        object.__setattr__(
            self, "p_nominal",
            parameter_vector(0.0 if self.p_nominal is None else self.p_nominal,
                             int(self.p.shape[0]), "p_nominal"),
        )
        if self.rhs.shape[0] != self.x.shape[0]:
            raise DimensionError(
                f"rhs must have {self.x.shape[0]} rows (one per state), got {self.rhs.shape[0]}"
            )
        free = ca.symvar(ca.vertcat(self.rhs, self.y))
        known = {s.name() for s in ca.symvar(ca.vertcat(self.x, self.u, self.p))}
        unknown = [s.name() for s in free if s.name() not in known]
        if unknown:
            raise ValidationError(
                f"rhs/y depend on symbols that are neither states, inputs nor parameters: "
                f"{unknown}"
            )
        y_bad = [s.name() for s in ca.symvar(self.y)
                 if s.name() in {v.name() for v in ca.symvar(self.u)}]
        if y_bad:
            raise ValidationError(f"y must not depend on the inputs, got {y_bad}")
        for attr, size, default in (
            ("state_names", self.nx, "x"),
            ("input_names", self.nu, "u"),
            ("output_names", self.ny, "y"),
            ("state_units", self.nx, "-"),
            ("input_units", self.nu, "-"),
            ("output_units", self.ny, "-"),
            ("parameter_names", self.n_p, "p"),
        ):
            names = tuple(getattr(self, attr))
            if not names:
                names = (
                    tuple(f"{default}{i}" for i in range(size)) if default != "-" else ("-",) * size
                )
            if len(names) != size:
                raise ValidationError(f"{attr} must have {size} entries, got {len(names)}")
            object.__setattr__(self, attr, names)
        f_p = ca.Function(
            f"{self.name}_f_p", [self.x, self.u, self.p], [self.rhs], ["x", "u", "p"], ["xdot"]
        )
        g_p = ca.Function(f"{self.name}_g_p", [self.x, self.p], [self.y], ["x", "p"], ["y"])
        object.__setattr__(self, "_f_p", f_p)
        object.__setattr__(self, "_g_p", g_p)
        if self.n_p == 0:
            f = ca.Function(f"{self.name}_f", [self.x, self.u], [self.rhs], ["x", "u"], ["xdot"])
            g = ca.Function(f"{self.name}_g", [self.x], [self.y], ["x"], ["y"])
        else:
            pn = ca.DM(self.p_nominal)
            rhs_n = ca.substitute(self.rhs, self.p, pn)
            y_n = ca.substitute(self.y, self.p, pn)
            f = ca.Function(f"{self.name}_f", [self.x, self.u], [rhs_n], ["x", "u"], ["xdot"])
            g = ca.Function(f"{self.name}_g", [self.x], [y_n], ["x"], ["y"])
        object.__setattr__(self, "_f", f)
        object.__setattr__(self, "_g", g)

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
    def n_p(self) -> int:
        """Number of parameters (0: none)."""
        return int(self.p.shape[0])

    @property
    def f(self) -> ca.Function:
        """CasADi function ``(x, u) -> ẋ`` at the nominal parameters."""
        return self._f  # type: ignore[attr-defined]

    @property
    def g(self) -> ca.Function:
        """CasADi function ``x -> y`` at the nominal parameters."""
        return self._g  # type: ignore[attr-defined]

    @property
    def f_p(self) -> ca.Function:
        """CasADi function ``(x, u, p) -> ẋ`` (``p`` of length :attr:`n_p`, possibly 0)."""
        return self._f_p  # type: ignore[attr-defined]

    @property
    def g_p(self) -> ca.Function:
        """CasADi function ``(x, p) -> y``."""
        return self._g_p  # type: ignore[attr-defined]

    def parameters(self, p: Any = None) -> np.ndarray:
        """Validated parameter values (None: :attr:`p_nominal`); typed errors for bad ones."""
        if p is None:
            return self.p_nominal.copy()
        return parameter_vector(p, self.n_p, "p")

    def at_parameters(self, p: Any) -> Model:
        """The model with the parameters fixed at ``p`` (a model without parameters)."""
        pv = self.parameters(p)
        if self.n_p == 0:
            return self
        rhs = ca.substitute(self.rhs, self.p, ca.DM(pv))
        y = ca.substitute(self.y, self.p, ca.DM(pv))
        return Model(
            self.x, self.u, rhs, y, self.name, self.state_names, self.input_names,
            self.output_names, self.state_units, self.input_units, self.output_units,
        )

    def jacobians(self, p: Any = None) -> ca.Function:
        """CasADi function ``(x, u) -> (∂f/∂x, ∂f/∂u, ∂g/∂x)`` at the parameters ``p``.

        None: the nominal parameters. Derived symbolically.
        """
        pv = ca.DM(self.parameters(p))
        return ca.Function(
            f"{self.name}_jac",
            [self.x, self.u],
            [
                ca.substitute(ca.jacobian(self.rhs, self.x), self.p, pv),
                ca.substitute(ca.jacobian(self.rhs, self.u), self.p, pv),
                ca.substitute(ca.jacobian(self.y, self.x), self.p, pv),
            ],
            ["x", "u"],
            ["A", "B", "C"],
        )

    def linearize(self, x0: Any, u0: Any, p: Any = None) -> LinearModel:
        """Continuous linear model ẋ ≈ A δx + B δu, δy = C δx about ``(x0, u0)`` at ``p``.

        ``p``: parameter values (None: the nominal ones).
        """
        x0 = as_vector(x0, "x0", self.nx)
        u0 = as_vector(u0, "u0", self.nu)
        A, B, C = self.jacobians(p)(x0, u0)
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
        p: Any = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Solve f(x, u, p) = 0 for the free states and inputs, the others held at their guesses.

        ``p``: the parameter values (None: the nominal ones).

        Uses CasADi's Newton root-finder on the system restricted to the non-trivial equations (a
        least-squares IPOPT solve when the system is not square). Returns ``(x_trim, u_trim)``.

        Raises
        ------
        MpcCasadiError
            When no equilibrium is found to ``tol``.

        """
        x_guess = as_vector(x_guess, "x_guess", self.nx)
        u_guess = as_vector(u_guess, "u_guess", self.nu)
        pv = self.parameters(p)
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
        res = self.f_p(xs, us, ca.DM(pv))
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
        resid = float(np.max(np.abs(np.array(self.f_p(x_t, u_t, pv)))))
        if resid > tol:
            raise MpcCasadiError(f"no equilibrium found: max |f(x, u)| = {resid:.3g} > {tol:g}")
        return x_t, u_t

    def output(self, x: Any, p: Any = None) -> np.ndarray:
        """Evaluate the output y = g(x, p) (None: the nominal parameters)."""
        x = as_vector(x, "x", self.nx)
        if p is None:
            return np.array(self.g(x)).reshape(-1)
        return np.array(self.g_p(x, self.parameters(p))).reshape(-1)
