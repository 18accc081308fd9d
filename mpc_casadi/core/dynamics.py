"""Discrete-time prediction models: RK4 or CasADi-integrator steps, disturbance augmentation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.model import Model
from mpc_casadi.core.validation import as_vector, one_of, positive_float, positive_int

DISTURBANCE_KINDS = ("output", "input", "none")


@dataclass(frozen=True)
class DiscreteModel:
    """x⁺ = F(x, u), y = g(x) with sample time ``dt``, for CasADi functions ``F`` and ``g``.

    Parameters
    ----------
    F
        CasADi function ``(x, u) -> x⁺`` (column vectors).
    g
        CasADi function ``x -> y``.
    dt
        Sample time [s].
    name, state_names, input_names, output_names
        Labels (default ``x0, …``).

    """

    F: ca.Function
    g: ca.Function
    dt: float
    name: str = "discrete_model"
    state_names: tuple[str, ...] = field(default=())
    input_names: tuple[str, ...] = field(default=())
    output_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for attr, n_in in (("F", 2), ("g", 1)):
            fun = getattr(self, attr)
            if not isinstance(fun, ca.Function):
                raise ValidationError(
                    f"{attr} must be a casadi.Function, got {type(fun).__name__}"
                )
            if fun.n_in() != n_in or fun.n_out() != 1:
                raise ValidationError(
                    f"{attr} must have {n_in} input(s) and 1 output, got {fun.n_in()} and "
                    f"{fun.n_out()}"
                )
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
        F = ca.Function("F", [model.x, model.u], [rk4(model.f, model.x, model.u, dt, substeps)])
        return cls(F, model.g, dt, model.name, model.state_names, model.input_names,
                   model.output_names)

    def step(self, x: Any, u: Any) -> np.ndarray:
        """Evaluate x⁺ = F(x, u)."""
        return np.asarray(
            self.F(as_vector(x, "x", self.nx), as_vector(u, "u", self.nu))
        ).reshape(-1)

    def output(self, x: Any) -> np.ndarray:
        """Evaluate y = g(x)."""
        return np.asarray(self.g(as_vector(x, "x", self.nx))).reshape(-1)


def rk4(f: ca.Function, x: Any, u: Any, h: float, substeps: int) -> Any:
    """Symbolic RK4 with ``substeps`` steps of ``h/substeps`` for ẋ = f(x, u), u held."""
    step = h / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + step / 2 * k1, u)
        k3 = f(x + step / 2 * k2, u)
        k4 = f(x + step * k3, u)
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
        self.nd = {"output": self.ny, "input": self.nu, "none": 0}[self.kind]
        self.nz = self.nx + self.nd
        self.discrete = isinstance(model, DiscreteModel)
        z = ca.SX.sym("z", self.nz)
        x, d = z[: self.nx], z[self.nx :]
        y = model.g(x)
        if self.kind == "output":
            y = y + d
        self.output = ca.Function("h_aug", [z], [y], ["z"], ["y"])
        self.output_jac = ca.Function(
            "h_aug_jac", [z], [y, ca.jacobian(y, z)], ["z"], ["y", "C"]
        )

    def step_function(self, h: float, substeps: int = 1, integrator: str = "rk4") -> ca.Function:
        """CasADi function ``(z, u) -> z⁺`` over a time ``h``.

        Continuous models: ``substeps`` RK4 steps, or one call of a CasADi integrator plugin.
        Discrete models: ``h/dt`` applications of F (``h`` must be a multiple of ``dt``).
        """
        model = self.model
        nx = self.nx
        if self.discrete:
            ratio = h / model.dt
            m = round(ratio)
            if m < 1 or abs(ratio - m) > 1e-9 * max(1.0, ratio):
                raise ValidationError(
                    f"the interval {h} s must be a multiple of the discrete model's dt={model.dt}"
                )
            sym = ca.SX if _sx_callable(model.F) else ca.MX
            z = sym.sym("z", self.nz)
            u = sym.sym("u", self.nu)
            x = z[:nx]
            uu = u + z[nx:] if self.kind == "input" else u
            for _ in range(m):
                x = model.F(x, uu)
            return ca.Function("F_aug", [z, u], [ca.vertcat(x, z[nx:])], ["z", "u"], ["zf"])
        if integrator == "rk4":
            z = ca.SX.sym("z", self.nz)
            u = ca.SX.sym("u", self.nu)
            x = z[:nx]
            uu = u + z[nx:] if self.kind == "input" else u
            xf = rk4(model.f, x, uu, h, substeps)
            return ca.Function("F_aug", [z, u], [ca.vertcat(xf, z[nx:])], ["z", "u"], ["zf"])
        z = ca.MX.sym("z", self.nz)
        u = ca.MX.sym("u", self.nu)
        xs = ca.MX.sym("x", nx)
        ds = ca.MX.sym("d", self.nd)
        us = ca.MX.sym("u", self.nu)
        uu = us + ds if self.kind == "input" else us
        dae = {"x": xs, "p": ca.vertcat(us, ds), "ode": model.f(xs, uu)}
        intg = ca.integrator("interval", integrator, dae, 0.0, h, {})
        xf = intg(x0=z[:nx], p=ca.vertcat(u, z[nx:]))["xf"]
        return ca.Function("F_aug", [z, u], [ca.vertcat(xf, z[nx:])], ["z", "u"], ["zf"])


def with_jacobians(step: ca.Function) -> ca.Function:
    """``(z, u) -> (z⁺, ∂z⁺/∂z, ∂z⁺/∂u)`` of a step function, by CasADi AD."""
    sym = ca.SX if step.is_a("SXFunction") else ca.MX
    z = sym.sym("z", step.size1_in(0))
    u = sym.sym("u", step.size1_in(1))
    zf = step(z, u)
    return ca.Function(
        "F_aug_jac", [z, u], [zf, ca.jacobian(zf, z), ca.jacobian(zf, u)], ["z", "u"],
        ["zf", "A", "B"],
    )


def _sx_callable(fun: ca.Function) -> bool:
    try:
        fun(ca.SX.sym("x", fun.size1_in(0)), ca.SX.sym("u", fun.size1_in(1)))
    except RuntimeError:
        return False
    return True
