"""Discrete-time prediction models: RK4 or CasADi-integrator steps, disturbance augmentation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.model import Model
from mpc_casadi.core.parameters import parameter_vector
from mpc_casadi.core.validation import as_vector, one_of, positive_float, positive_int

DISTURBANCE_KINDS = ("output", "input", "none")


@dataclass(frozen=True)
class DiscreteModel:
    """x⁺ = F(x, u, p), y = g(x, p) with sample time ``dt``, for CasADi functions ``F``, ``g``.

    Parameters
    ----------
    F
        CasADi function ``(x, u) -> x⁺`` or, with parameters, ``(x, u, p) -> x⁺``.
    g
        CasADi function ``x -> y`` or ``(x, p) -> y``.
    dt
        Sample time [s].
    name, state_names, input_names, output_names
        Labels (default ``x0, …``).
    p_nominal
        Nominal parameter values (required when ``F`` or ``g`` takes parameters).

    """

    F: ca.Function
    g: ca.Function
    dt: float
    name: str = "discrete_model"
    state_names: tuple[str, ...] = field(default=())
    input_names: tuple[str, ...] = field(default=())
    output_names: tuple[str, ...] = field(default=())
    p_nominal: Any = None

    def __post_init__(self) -> None:
        for attr, n_in in (("F", (2, 3)), ("g", (1, 2))):
            fun = getattr(self, attr)
            if not isinstance(fun, ca.Function):
                raise ValidationError(
                    f"{attr} must be a casadi.Function, got {type(fun).__name__}"
                )
            if fun.n_in() not in n_in or fun.n_out() != 1:
                raise ValidationError(
                    f"{attr} must have {n_in[0]} input(s) (or {n_in[1]} with parameters) and 1 "
                    f"output, got {fun.n_in()} and {fun.n_out()}"
                )
        n_p = {self.F.size1_in(2) if self.F.n_in() == 3 else None,
               self.g.size1_in(1) if self.g.n_in() == 2 else None} - {None}
        if len(n_p) > 1:
            raise DimensionError(f"F and g take parameter vectors of different sizes: {n_p}")
        n_p_val = n_p.pop() if n_p else 0
        if n_p_val and self.p_nominal is None:
            raise ValidationError(
                f"a discrete model with {n_p_val} parameters needs their nominal values p_nominal"
            )
        object.__setattr__(self, "p_nominal", parameter_vector(
            0.0 if self.p_nominal is None else self.p_nominal, n_p_val, "p_nominal"))
        object.__setattr__(self, "dt", positive_float(self.dt, "dt"))
        nx = self.F.size1_in(0)
        if self.F.size1_out(0) != nx or self.g.size1_in(0) != nx:
            raise DimensionError(
                f"F must map a state of size {nx} to the same size and g take it, got "
                f"F: {self.F.size1_in(0)}->{self.F.size1_out(0)}, g: {self.g.size1_in(0)}"
            )
        for attr, size, default in (
            ("state_names", self.nx, "x"),
            ("input_names", self.nu, "u"),
            ("output_names", self.ny, "y"),
        ):
            names = tuple(getattr(self, attr)) or tuple(f"{default}{i}" for i in range(size))
            if len(names) != size:
                raise ValidationError(f"{attr} must have {size} entries, got {len(names)}")
            object.__setattr__(self, attr, names)

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.F.size1_in(0))

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return int(self.F.size1_in(1))

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return int(self.g.size1_out(0))

    @property
    def n_p(self) -> int:
        """Number of parameters (0: none)."""
        return int(self.p_nominal.shape[0])

    @property
    def F_p(self) -> ca.Function:
        """``(x, u, p) -> x⁺`` (wraps a two-argument ``F``)."""
        if self.F.n_in() == 3:
            return self.F
        return _with_parameter(self.F, self.n_p)

    @property
    def g_p(self) -> ca.Function:
        """``(x, p) -> y`` (wraps a one-argument ``g``)."""
        if self.g.n_in() == 2:
            return self.g
        return _with_parameter(self.g, self.n_p)

    def parameters(self, p: Any = None) -> np.ndarray:
        """Validated parameter values (None: :attr:`p_nominal`)."""
        if p is None:
            return self.p_nominal.copy()
        return parameter_vector(p, self.n_p, "p")

    @classmethod
    def from_linear(cls, model: LinearModel) -> DiscreteModel:
        """The discrete linear model x⁺ = A x + B u, y = C x (``model`` must be discrete)."""
        if not isinstance(model, LinearModel) or not model.is_discrete:
            raise ValidationError("from_linear needs a discrete LinearModel (call discretize)")
        x = ca.SX.sym("x", model.nx)
        u = ca.SX.sym("u", model.nu)
        F = ca.Function("F", [x, u], [ca.DM(model.A) @ x + ca.DM(model.B) @ u])
        g = ca.Function("g", [x], [ca.DM(model.C) @ x])
        return cls(F, g, model.dt, "linear", model.state_names, model.input_names,
                   model.output_names)

    @classmethod
    def from_model(cls, model: Model, dt: float, substeps: int = 1) -> DiscreteModel:
        """RK4 discretisation of a continuous :class:`Model` (``substeps`` steps per ``dt``)."""
        dt = positive_float(dt, "dt")
        positive_int(substeps, "substeps")
        if model.n_p == 0:
            F = ca.Function("F", [model.x, model.u],
                            [rk4(model.f, model.x, model.u, dt, substeps)])
            return cls(F, model.g, dt, model.name, model.state_names, model.input_names,
                       model.output_names)
        F = ca.Function("F", [model.x, model.u, model.p],
                        [rk4(model.f_p, model.x, model.u, dt, substeps, model.p)])
        return cls(F, model.g_p, dt, model.name, model.state_names, model.input_names,
                   model.output_names, model.p_nominal)

    def step(self, x: Any, u: Any, p: Any = None) -> np.ndarray:
        """Evaluate x⁺ = F(x, u, p) (``p`` None: the nominal parameters)."""
        x, u = as_vector(x, "x", self.nx), as_vector(u, "u", self.nu)
        if self.n_p == 0 and self.F.n_in() == 2:
            return np.asarray(self.F(x, u)).reshape(-1)
        return np.asarray(self.F_p(x, u, self.parameters(p))).reshape(-1)

    def output(self, x: Any, p: Any = None) -> np.ndarray:
        """Evaluate y = g(x, p)."""
        x = as_vector(x, "x", self.nx)
        if self.g.n_in() == 1:
            return np.asarray(self.g(x)).reshape(-1)
        return np.asarray(self.g_p(x, self.parameters(p))).reshape(-1)


def _with_parameter(fun: ca.Function, n_p: int) -> ca.Function:
    """``fun`` with an extra (unused) parameter input of size ``n_p`` as its last argument."""
    sym = ca.SX if fun.is_a("SXFunction") else ca.MX
    args = [sym.sym(f"a{j}", fun.size1_in(j)) for j in range(fun.n_in())]
    p = sym.sym("p", n_p)
    names = [*fun.name_in(), "p"]
    return ca.Function(f"{fun.name()}_p", [*args, p], [fun(*args)], names, list(fun.name_out()))


def rk4(f: ca.Function, x: Any, u: Any, h: float, substeps: int, p: Any = None) -> Any:
    """Symbolic RK4 with ``substeps`` steps of ``h/substeps`` for ẋ = f(x, u[, p]), u held.

    ``p`` given: ``f`` takes the parameters as a third argument (held over the interval).
    """
    step = h / substeps
    args = () if p is None else (p,)
    for _ in range(substeps):
        k1 = f(x, u, *args)
        k2 = f(x + step / 2 * k1, u, *args)
        k3 = f(x + step / 2 * k2, u, *args)
        k4 = f(x + step * k3, u, *args)
        x = x + step / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


class AugmentedDynamics:
    """A model with constant disturbance states ``d`` appended: ``z = [x; d]``, ``d⁺ = d``.

    ``kind="output"``: ``y = g(x) + d`` (nd = ny); ``kind="input"``: the model is driven by
    ``u + d`` (nd = nu); ``kind="none"``: no disturbance (nd = 0, z = x).

    Parameters
    ----------
    model
        A continuous :class:`Model` or a :class:`DiscreteModel`.
    kind
        Disturbance model.

    """

    def __init__(self, model: Model | DiscreteModel, kind: str = "output") -> None:
        if not isinstance(model, (Model, DiscreteModel)):
            raise ValidationError(
                f"model must be a mpc_casadi.Model or a DiscreteModel, got {type(model).__name__}"
            )
        self.model = model
        self.kind = one_of(kind, "disturbance kind", DISTURBANCE_KINDS)
        self.nx, self.nu, self.ny = model.nx, model.nu, model.ny
        self.n_p = model.n_p
        self.p_nominal = model.p_nominal.copy()
        self.nd = {"output": self.ny, "input": self.nu, "none": 0}[self.kind]
        self.nz = self.nx + self.nd
        self.discrete = isinstance(model, DiscreteModel)
        g_p = model.g_p
        z = ca.SX.sym("z", self.nz)
        p = ca.SX.sym("p", self.n_p)
        x, d = z[: self.nx], z[self.nx :]
        y = g_p(x, p)
        if self.kind == "output":
            y = y + d
        #: ``(z, p) -> y`` and ``(z, p) -> (y, ∂y/∂z)``
        self.output_p = ca.Function("h_aug_p", [z, p], [y], ["z", "p"], ["y"])
        self.output_jac_p = ca.Function(
            "h_aug_jac_p", [z, p], [y, ca.jacobian(y, z)], ["z", "p"], ["y", "C"]
        )
        y_n = ca.substitute(y, p, ca.DM(self.p_nominal)) if self.n_p else y
        self.output = ca.Function("h_aug", [z], [y_n], ["z"], ["y"])
        self.output_jac = ca.Function(
            "h_aug_jac", [z], [y_n, ca.jacobian(y_n, z)], ["z"], ["y", "C"]
        )

    def step_function(
        self, h: float, substeps: int = 1, integrator: str = "rk4", *, parametric: bool = False
    ) -> ca.Function:
        """CasADi function ``(z, u) -> z⁺`` over a time ``h`` (``parametric``: ``(z, u, p)``).

        Continuous models: ``substeps`` RK4 steps, or one call of a CasADi integrator plugin.
        Discrete models: ``h/dt`` applications of F (``h`` must be a multiple of ``dt``).
        Without ``parametric`` the parameters are held at their nominal values; with it they
        are the third input (held over the interval; length :attr:`n_p`, possibly 0).
        """
        if parametric:
            return self._step_p(h, substeps, integrator)
        if self.n_p == 0:
            return self._step_p(h, substeps, integrator, nominal=True)
        fn = self._step_p(h, substeps, integrator)
        sym = ca.SX if fn.is_a("SXFunction") else ca.MX
        z = sym.sym("z", self.nz)
        u = sym.sym("u", self.nu)
        zf = fn(z, u, ca.DM(self.p_nominal))
        return ca.Function("F_aug", [z, u], [zf], ["z", "u"], ["zf"])

    def _step_p(
        self, h: float, substeps: int, integrator: str, nominal: bool = False
    ) -> ca.Function:
        model = self.model
        nx = self.nx
        n_in = ["z", "u"] if nominal else ["z", "u", "p"]
        if self.discrete:
            ratio = h / model.dt
            m = round(ratio)
            if m < 1 or abs(ratio - m) > 1e-9 * max(1.0, ratio):
                raise ValidationError(
                    f"the interval {h} s must be a multiple of the discrete model's dt={model.dt}"
                )
            F = model.F if nominal and model.F.n_in() == 2 else model.F_p
            sym = ca.SX if _sx_callable(F) else ca.MX
            z = sym.sym("z", self.nz)
            u = sym.sym("u", self.nu)
            p = sym.sym("p", self.n_p)
            x = z[:nx]
            uu = u + z[nx:] if self.kind == "input" else u
            for _ in range(m):
                x = F(x, uu) if F.n_in() == 2 else F(x, uu, p)
            ins = [z, u] if nominal else [z, u, p]
            return ca.Function("F_aug", ins, [ca.vertcat(x, z[nx:])], n_in, ["zf"])
        if integrator == "rk4":
            z = ca.SX.sym("z", self.nz)
            u = ca.SX.sym("u", self.nu)
            p = ca.SX.sym("p", self.n_p)
            x = z[:nx]
            uu = u + z[nx:] if self.kind == "input" else u
            if nominal:
                xf = rk4(model.f, x, uu, h, substeps)
            else:
                xf = rk4(model.f_p, x, uu, h, substeps, p)
            ins = [z, u] if nominal else [z, u, p]
            return ca.Function("F_aug", ins, [ca.vertcat(xf, z[nx:])], n_in, ["zf"])
        z = ca.MX.sym("z", self.nz)
        u = ca.MX.sym("u", self.nu)
        p = ca.MX.sym("p", self.n_p)
        xs = ca.MX.sym("x", nx)
        ds = ca.MX.sym("d", self.nd)
        us = ca.MX.sym("u", self.nu)
        ps = ca.MX.sym("p", self.n_p)
        uu = us + ds if self.kind == "input" else us
        ode = model.f(xs, uu) if nominal else model.f_p(xs, uu, ps)
        dae = {"x": xs, "p": ca.vertcat(us, ds, ps), "ode": ode}
        intg = ca.integrator("interval", integrator, dae, 0.0, h, {})
        pv = ca.vertcat(u, z[nx:]) if nominal else ca.vertcat(u, z[nx:], p)
        xf = intg(x0=z[:nx], p=pv)["xf"]
        ins = [z, u] if nominal else [z, u, p]
        return ca.Function("F_aug", ins, [ca.vertcat(xf, z[nx:])], n_in, ["zf"])


def with_jacobians(step: ca.Function) -> ca.Function:
    """``(z, u[, p]) -> (z⁺, ∂z⁺/∂z, ∂z⁺/∂u)`` of a step function, by CasADi AD."""
    sym = ca.SX if step.is_a("SXFunction") else ca.MX
    z = sym.sym("z", step.size1_in(0))
    u = sym.sym("u", step.size1_in(1))
    extra = [sym.sym("p", step.size1_in(2))] if step.n_in() == 3 else []
    zf = step(z, u, *extra)
    return ca.Function(
        "F_aug_jac", [z, u, *extra], [zf, ca.jacobian(zf, z), ca.jacobian(zf, u)],
        ["z", "u", *(["p"] if extra else [])], ["zf", "A", "B"],
    )


def _sx_callable(fun: ca.Function) -> bool:
    try:
        fun(*(ca.SX.sym(f"a{j}", fun.size1_in(j)) for j in range(fun.n_in())))
    except RuntimeError:
        return False
    return True
