"""CasADi C code generation of a model's functions (f, g and an RK4 step) into a bundle."""

from __future__ import annotations

from pathlib import Path

import casadi as ca

from mpc_casadi.core.errors import CodegenError, ValidationError
from mpc_casadi.core.model import Model
from mpc_casadi.core.validation import positive_float, positive_int


def rk4_step(model: Model, dt: float, substeps: int) -> ca.Function:
    """CasADi function ``(x, u) -> x(t + dt)`` by ``substeps`` classic RK4 steps of ``model.f``."""
    dt = positive_float(dt, "dt")
    substeps = positive_int(substeps, "substeps")
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    h = dt / substeps
    xk = x
    for _ in range(substeps):
        k1 = model.f(xk, u)
        k2 = model.f(xk + 0.5 * h * k1, u)
        k3 = model.f(xk + 0.5 * h * k2, u)
        k4 = model.f(xk + h * k3, u)
        xk = xk + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("step", [x, u], [xk], ["x", "u"], ["x_next"])


def generate_model(
    model: Model, out_dir: Path, prefix: str, precision: str, dt: float | None, substeps: int
) -> tuple[list[Path], tuple[str, ...]]:
    """Write ``<prefix>_model.c/.h`` with ``<prefix>_model_f``, ``_g`` and ``_step``.

    Returns
    -------
    tuple
        The paths written and the generated function names. The functions use CasADi's calling
        convention (``arg``/``res`` pointer arrays, ``<name>_work`` for the work sizes) with
        ``casadi_real`` = the bundle's real type and ``casadi_int`` = ``int``.

    """
    if not isinstance(model, Model):
        raise ValidationError(
            f"include_model must be an mpc_casadi Model, got {type(model).__name__}"
        )
    if dt is None:
        raise CodegenError("the controller's plant has no sample time; cannot build the RK4 step")
    base = f"{prefix}_model"
    names = (f"{base}_f", f"{base}_g", f"{base}_step")
    x = ca.SX.sym("x", model.nx)
    u = ca.SX.sym("u", model.nu)
    f = ca.Function(names[0], [x, u], [model.f(x, u)], ["x", "u"], ["xdot"])
    g = ca.Function(names[1], [x], [model.g(x)], ["x"], ["y"])
    step = rk4_step(model, dt, substeps)
    step = ca.Function(names[2], [x, u], [step(x, u)], ["x", "u"], ["x_next"])
    opts = {
        "with_header": True,
        "casadi_real": "double" if precision == "double" else "float",
        "casadi_int": "int",
        "prefix": f"{base}_",
    }
    cg = ca.CodeGenerator(f"{base}.c", opts)
    for fn in (f, g, step):
        cg.add(fn)
    cg.generate(str(out_dir) + "/")
    paths = [out_dir / f"{base}.c", out_dir / f"{base}.h"]
    for pth in paths:
        if not pth.exists():
            raise CodegenError(f"CasADi did not write {pth}")
    return paths, names
