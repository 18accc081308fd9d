"""Plant simulation (CasADi or linear models), sub-stepped inside the control period."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpc_casadi.core.errors import CodegenError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.model import Model
from mpc_casadi.core.validation import as_vector, one_of, positive_float, positive_int

INTEGRATORS = ("rk", "cvodes", "idas", "collocation")
PLANT_STEPS = ("auto", "fused", "c", "integrator")
"""How a CasADi plant is stepped: ``"fused"`` — one expanded SX function for the whole period
(every RK4 sub-step and a CasADi projection), ``"c"`` — the same function compiled with the
system C compiler, its numeric constants lifted into a parameter vector so that the library
is cached by the model's structure (plants that differ only in their numbers share one
compilation, in any process), ``"integrator"`` — one ``casadi.integrator`` call per sub-step (the
original, pure path), ``"auto"`` — ``"fused"`` for the ``"rk"`` integrator, else
``"integrator"``."""

CACHE_ENV = "MPC_CASADI_CACHE"
"""Environment variable naming the folder of compiled plant steps (default
``~/.cache/mpc_casadi/plant``)."""

Projection = Callable[[np.ndarray], np.ndarray] | ca.Function


@dataclass(frozen=True)
class SensorSettings:
    """Measurement model: ``y_meas = g(x) + offset + noise``, Gaussian noise with ``noise_std``.

    ``seed`` makes the noise repeatable. Scalars broadcast over the outputs.
    """

    noise_std: Any = 0.0
    offset: Any = 0.0
    seed: int | None = 0

    def __post_init__(self) -> None:
        if np.any(np.asarray(self.noise_std, dtype=float) < 0):
            raise ValidationError(f"noise_std must be ≥ 0, got {self.noise_std!r}")


class LinearPlant:
    """A :class:`LinearModel` as a simulated plant: ``x⁺ = A x + B u``, ``y = C x``.

    A continuous model is discretised exactly (zero-order hold) over one sub-step; a discrete one
    is stepped once per control period (its ``dt`` must equal the simulator's).
    """

    def __init__(self, linear: LinearModel) -> None:
        if not isinstance(linear, LinearModel):
            raise ValidationError(f"expected a LinearModel, got {type(linear).__name__}")
        self.linear = linear
        self.A, self.B, self.C = linear.A, linear.B, linear.C
        self.state_names = linear.state_names
        self.input_names = linear.input_names
        self.output_names = linear.output_names
        self.name = "linear_plant"

    @property
    def nx(self) -> int:
        """Number of states."""
        return self.linear.nx

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.linear.nu

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.linear.ny

    def output(self, x: Any) -> np.ndarray:
        """Evaluate the output y = C x."""
        return self.C @ as_vector(x, "x", self.nx)


@dataclass
class Simulator:
    """Integrates the plant over one control period per :meth:`make_step`, input held constant.

    Parameters
    ----------
    model
        The plant: a nonlinear :class:`Model`, or a :class:`LinearModel` (continuous or
        discrete), which is wrapped in a :class:`LinearPlant`.
    dt
        Control period in seconds.
    x0
        Initial state.
    substeps
        Integrator calls per period (each followed by ``projection``); a discrete linear model
        is stepped once per period.
    integrator
        CasADi integrator plugin: ``"rk"`` (fixed-step RK4, fast) or ``"cvodes"``, ``"idas"``,
        ``"collocation"``.
    projection
        Optional map applied to the state after every sub-step (e.g. the water surface): a
        Python callable on a state vector, or a ``casadi.Function`` ``x -> x`` (which the
        ``"fused"`` and ``"c"`` plant steps build into the compiled period).
    sensors
        Measurement noise and offset.
    plant_step
        One of :data:`PLANT_STEPS`. All give the same trajectories (to rounding) for ``"rk"``.
    p
        The plant's parameter values (a :class:`Model` with parameters; None: its nominal
        values). The plant may run other values than the controller; :meth:`set_parameters`
        changes them between steps (e.g. a time-varying parameter).

    """

    model: Any
    dt: float
    x0: Any
    substeps: int = 10
    integrator: str = "rk"
    projection: Projection | None = None
    sensors: SensorSettings = field(default_factory=SensorSettings)
    plant_step: str = "auto"
    p: Any = None

    def __post_init__(self) -> None:
        self.dt = positive_float(self.dt, "dt")
        self.substeps = positive_int(self.substeps, "substeps")
        one_of(self.integrator, "integrator", INTEGRATORS)
        one_of(self.plant_step, "plant_step", PLANT_STEPS)
        if self.plant_step in ("fused", "c") and self.integrator != "rk":
            raise ValidationError(
                f"plant_step={self.plant_step!r} needs integrator='rk', got {self.integrator!r}"
            )
        if isinstance(self.model, LinearModel):
            self.model = LinearPlant(self.model)
        if not isinstance(self.model, (Model, LinearPlant)):
            raise ValidationError(
                f"model must be a Model or a LinearModel, got {type(self.model).__name__}"
            )
        self.x0 = as_vector(self.x0, "x0", self.model.nx)
        self._parametric_model = self.model if getattr(self.model, "n_p", 0) else None
        if self._parametric_model is None and self.p is not None and np.size(self.p):
            raise ValidationError("p was given but the plant model has no parameters")
        if self._parametric_model is not None:
            self.p = self._parametric_model.parameters(self.p)
            self._build(self._parametric_model.at_parameters(self.p))
        else:
            self._build(self.model)
        self.reset()

    def set_parameters(self, p: Any) -> None:
        """Run the plant at the parameter values ``p`` from now on (state kept)."""
        base = self._parametric_model
        if base is None:
            raise ValidationError("the plant model has no parameters")
        pv = base.parameters(p)
        if np.array_equal(pv, self.p):
            return
        self.p = pv
        self._build(base.at_parameters(pv))

    # -- construction -----------------------------------------------------------------------
    @property
    def step_mode(self) -> str:
        """The plant step in use: ``"fused"``, ``"c"``, ``"integrator"`` or ``"linear"``."""
        return self._mode

    def _build(self, model: Any) -> None:
        self.model = model
        nx, nu = model.nx, model.nu
        self._x_in = np.zeros(nx)
        self._u_in = np.zeros(nu)
        self._x_out = np.zeros(nx)
        self._py_projection = self.projection is not None and not isinstance(
            self.projection, ca.Function
        )
        if isinstance(model, LinearPlant):
            self._build_linear(model)
            return
        self._y_out = np.zeros(model.ny)
        gbuf, self._g_eval = model.g.buffer()
        gbuf.set_arg(0, memoryview(self._x_in))
        gbuf.set_res(0, memoryview(self._y_out))
        self._gbuf = gbuf
        mode = self.plant_step
        if mode == "auto":
            mode = "fused" if self.integrator == "rk" else "integrator"
        self._mode = mode
        h = self.dt / self.substeps
        if mode == "integrator":
            dae = {"x": model.x, "u": model.u, "ode": model.rhs}
            opts: dict[str, Any] = {}
            if self.integrator == "rk":
                opts["number_of_finite_elements"] = 1
            self._F = ca.integrator("plant", self.integrator, dae, 0.0, h, opts)
            return
        # one sub-step per call with a Python projection, the whole period otherwise
        per_call = 1 if self._py_projection else self.substeps
        proj = None if self._py_projection else self.projection
        fn, self._constants = period_function(model, h, per_call, proj, compiled=mode == "c")
        self._fn = fn
        buf, self._eval = fn.buffer()
        buf.set_arg(0, memoryview(self._x_in))
        buf.set_arg(1, memoryview(self._u_in))
        buf.set_arg(2, memoryview(self._constants))
        buf.set_res(0, memoryview(self._x_out))
        self._buf = buf  # keep the buffer (and its views) alive

    def _build_linear(self, plant: LinearPlant) -> None:
        self._mode = "linear"
        lin = plant.linear
        if lin.is_discrete:
            if abs(lin.dt - self.dt) > 1e-12 * self.dt:
                raise ValidationError(
                    f"the discrete plant has dt={lin.dt:g} s but the simulator dt={self.dt:g} s"
                )
            self._Ad, self._Bd, self._n_lin = lin.A, lin.B, 1
        else:
            d = lin.discretize(self.dt / self.substeps)
            self._Ad, self._Bd, self._n_lin = d.A, d.B, self.substeps

    def replace_model(self, model: Model | LinearModel) -> None:
        """Switch to another plant model mid-run (same states and inputs), e.g. lost buoyancy."""
        if isinstance(model, LinearModel):
            model = LinearPlant(model)
        if model.nx != self.model.nx or model.nu != self.model.nu:
            raise ValidationError(
                f"replacement model must have {self.model.nx} states and {self.model.nu} inputs"
            )
        if getattr(model, "n_p", 0):
            self._parametric_model = model
            self.p = model.parameters(None)
            model = model.at_parameters(self.p)
        else:
            self._parametric_model = None
        self._build(model)

    def reset(self, x0: Any = None) -> None:
        """Back to the initial (or given) state at t = 0, noise generator re-seeded."""
        self.x = self.x0.copy() if x0 is None else as_vector(x0, "x0", self.model.nx).copy()
        self.t = 0.0
        self._rng = np.random.default_rng(self.sensors.seed)
        ny = self.model.ny
        self._std = np.broadcast_to(np.asarray(self.sensors.noise_std, dtype=float), (ny,)).copy()
        self._offset = np.broadcast_to(np.asarray(self.sensors.offset, dtype=float), (ny,)).copy()
        self._noisy = bool(np.any(self._std > 0))

    # -- stepping ---------------------------------------------------------------------------
    def output(self) -> np.ndarray:
        """The true (noise-free) outputs of the current state."""
        if self._mode == "linear":
            return self.model.C @ self.x
        self._x_in[:] = self.x
        self._g_eval()
        return self._y_out.copy()

    def measure(self) -> np.ndarray:
        """A noisy measurement of the current outputs."""
        y = self.output() + self._offset
        if self._noisy:
            y = y + self._std * self._rng.standard_normal(y.shape[0])
        return y

    def _project(self, x: np.ndarray) -> np.ndarray:
        p = self.projection
        if p is None:
            return x
        if isinstance(p, ca.Function):
            return np.asarray(p(x)).reshape(-1)
        return p(x)

    def advance(self, u: Any) -> np.ndarray:
        """Apply ``u`` for one period without measuring; return the new state."""
        if not (
            type(u) is np.ndarray
            and u.dtype == np.float64
            and u.shape == self._u_in.shape
            and np.isfinite(u).all()
        ):  # the general (validating) path; a finite float vector of the right size is as is
            u = as_vector(u, "u", self.model.nu)
        mode = self._mode
        if mode == "integrator":
            x = self.x
            for _ in range(self.substeps):
                x = np.asarray(self._F(x0=x, u=u)["xf"]).reshape(-1)
                x = self._project(x)
        elif mode == "linear":
            x = self.x
            for _ in range(self._n_lin):
                x = self._project(self._Ad @ x + self._Bd @ u)
        else:
            self._u_in[:] = u
            self._x_in[:] = self.x
            if self._py_projection:
                for _ in range(self.substeps):
                    self._eval()
                    self._x_in[:] = self.projection(self._x_out)  # type: ignore[misc]
                x = self._x_in.copy()
            else:
                self._eval()
                x = self._x_out.copy()
        self.x = x
        self.t += self.dt
        return x

    def make_step(self, u: Any) -> np.ndarray:
        """Apply ``u`` for one period; return the measurement at the end of it."""
        self.advance(u)
        return self.measure()


_PERIOD_CACHE: dict[tuple[Any, ...], ca.Function] = {}


def period_function(
    model: Model,
    h: float,
    substeps: int,
    projection: ca.Function | None = None,
    *,
    compiled: bool = False,
) -> tuple[ca.Function, np.ndarray]:
    """The plant over ``substeps`` classic RK4 steps of length ``h`` as ``(x, u, c) -> x``.

    Same arithmetic as CasADi's ``"rk"`` integrator with one finite element per sub-step, each
    sub-step followed by ``projection``. The model's numbers are lifted into the input ``c``
    (returned with their values, see :func:`lift_constants`), so the expanded SX function —
    or, with ``compiled``, its C library — is built once per model *structure* and process
    (and compiled once per structure on the machine) and shared by every plant that differs
    only in its parameters.
    """
    f_lifted, values = lift_constants(model.f)
    key = (
        f_lifted.serialize(),
        float(h),
        int(substeps),
        projection.serialize() if projection is not None else None,
        bool(compiled),
    )
    fn = _PERIOD_CACHE.get(key)
    if fn is None:
        x = ca.SX.sym("x", model.nx)
        u = ca.SX.sym("u", model.nu)
        c = ca.SX.sym("c", values.size)
        xk = x
        for _ in range(substeps):
            k1 = f_lifted(xk, u, c)
            k2 = f_lifted(xk + (h / 2) * k1, u, c)
            k3 = f_lifted(xk + (h / 2) * k2, u, c)
            k4 = f_lifted(xk + h * k3, u, c)
            xk = xk + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
            if projection is not None:
                xk = projection(xk)
        fn = ca.Function("plant_step", [x, u, c], [xk], ["x", "u", "c"], ["xf"])
        if compiled:
            fn = compile_function(fn)
        if len(_PERIOD_CACHE) > 64:
            _PERIOD_CACHE.clear()
        _PERIOD_CACHE[key] = fn
    return fn, values


def lift_constants(fn: ca.Function) -> tuple[ca.Function, np.ndarray]:
    """Rewrite an SX function ``f(a, b, …)`` as ``f(a, b, …, p)`` with its constants in ``p``.

    Every constant of the instruction list becomes an entry of the extra input ``p`` (returned
    with the values), the operations stay the same and in the same order, so
    ``lifted(a, b, …, values)`` evaluates exactly as ``fn(a, b, …)``. Two functions that differ
    only in their numbers have the same lifted function (and the same generated C).
    """
    if not fn.is_a("SXFunction"):
        fn = fn.expand()
    ins = [ca.SX.sym(f"in{j}", fn.nnz_in(j)) for j in range(fn.n_in())]
    outs = [ca.SX.zeros(fn.nnz_out(j)) for j in range(fn.n_out())]
    work: dict[int, Any] = {}
    params: list[Any] = []
    values: list[float] = []
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        o = fn.instruction_output(k)
        i = fn.instruction_input(k)
        if op == ca.OP_CONST:
            params.append(ca.SX.sym(f"c{len(values)}"))
            values.append(float(fn.instruction_constant(k)))
            work[o[0]] = params[-1]
        elif op == ca.OP_INPUT:
            work[o[0]] = ins[i[0]][i[1]]
        elif op == ca.OP_OUTPUT:
            outs[o[0]][o[1]] = work[i[0]]
        else:
            args = [work[a] for a in i if a >= 0]
            work[o[0]] = ca.SX.binary(op, *args) if len(args) == 2 else ca.SX.unary(op, args[0])
    p = ca.vertcat(*params) if params else ca.SX.sym("c", 0)
    lifted = ca.Function(
        fn.name(), [*ins, p], outs, [*fn.name_in(), "constants"], list(fn.name_out())
    )
    return lifted, np.array(values, dtype=float)


def _cache_dir() -> Path:
    root = os.environ.get(CACHE_ENV)
    return Path(root) if root else Path.home() / ".cache" / "mpc_casadi" / "plant"


def compile_function(fn: ca.Function, compiler: str | None = None) -> ca.Function:
    """Compile a CasADi function to a shared library with the C compiler and load it.

    The library is cached under :data:`CACHE_ENV` by a hash of the generated C source (which
    contains every number of the model), so a second call, in any process, only loads it.

    Raises
    ------
    CodegenError
        If no C compiler is found or the compilation fails.

    """
    cc = compiler or os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        raise CodegenError("plant_step='c' needs a C compiler (gcc or cc on PATH, or $CC)")
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("plant_step.c", {"with_header": False})
        gen.add(fn)
        src_path = Path(gen.generate(tmp + os.sep))
        source = src_path.read_text()
        digest = hashlib.sha256((cc + "\n" + source).encode()).hexdigest()[:20]
        cache = _cache_dir()
        lib = cache / f"plant_{digest}.so"
        if not lib.exists():
            cache.mkdir(parents=True, exist_ok=True)
            tmp_lib = Path(tmp) / lib.name
            proc = subprocess.run(
                [cc, "-O2", "-fPIC", "-shared", str(src_path), "-o", str(tmp_lib), "-lm"],
                capture_output=True,
                text=True,
            )
            if proc.returncode != 0:
                raise CodegenError(f"compiling the plant step failed: {proc.stderr.strip()}")
            staged = cache / f".{lib.name}.{os.getpid()}"
            shutil.copyfile(tmp_lib, staged)
            os.replace(staged, lib)  # atomic: concurrent workers never load a partial file
    return ca.external(fn.name(), str(lib))
