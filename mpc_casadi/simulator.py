"""Nonlinear plant simulation with a CasADi integrator, sub-stepped inside the control period."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from .errors import ValidationError
from .model import Model
from .validation import as_vector, one_of, positive_float, positive_int

INTEGRATORS = ("rk", "cvodes", "idas", "collocation")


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


@dataclass
class Simulator:
    """Integrates ẋ = f(x, u) over one control period per :meth:`make_step`, input held constant.

    Parameters
    ----------
    model
        The nonlinear plant (a :class:`Model`).
    dt
        Control period in seconds.
    x0
        Initial state.
    substeps
        Integrator calls per period (each followed by ``projection``).
    integrator
        CasADi integrator plugin: ``"rk"`` (fixed-step RK4, fast) or ``"cvodes"``, ``"idas"``,
        ``"collocation"``.
    projection
        Optional map applied to the state after every sub-step (e.g. the water surface).
    sensors
        Measurement noise and offset.

    """

    model: Model
    dt: float
    x0: Any
    substeps: int = 10
    integrator: str = "rk"
    projection: Callable[[np.ndarray], np.ndarray] | None = None
    sensors: SensorSettings = field(default_factory=SensorSettings)

    def __post_init__(self) -> None:
        self.dt = positive_float(self.dt, "dt")
        self.substeps = positive_int(self.substeps, "substeps")
        one_of(self.integrator, "integrator", INTEGRATORS)
        self.x0 = as_vector(self.x0, "x0", self.model.nx)
        self._build(self.model)
        self.reset()

    def _build(self, model: Model) -> None:
        h = self.dt / self.substeps
        dae = {"x": model.x, "u": model.u, "ode": model.rhs}
        opts: dict[str, Any] = {}
        if self.integrator == "rk":
            opts["number_of_finite_elements"] = 1
        self._F = ca.integrator("plant", self.integrator, dae, 0.0, h, opts)
        self.model = model

    def replace_model(self, model: Model) -> None:
        """Switch to another plant model mid-run (same states and inputs), e.g. lost buoyancy."""
        if model.nx != self.model.nx or model.nu != self.model.nu:
            raise ValidationError(
                f"replacement model must have {self.model.nx} states and {self.model.nu} inputs"
            )
        self._build(model)

    def reset(self, x0: Any = None) -> None:
        """Back to the initial (or given) state at t = 0, noise generator re-seeded."""
        self.x = self.x0.copy() if x0 is None else as_vector(x0, "x0", self.model.nx).copy()
        self.t = 0.0
        self._rng = np.random.default_rng(self.sensors.seed)
        ny = self.model.ny
        self._std = np.broadcast_to(np.asarray(self.sensors.noise_std, dtype=float), (ny,)).copy()
        self._offset = np.broadcast_to(np.asarray(self.sensors.offset, dtype=float), (ny,)).copy()

    def measure(self) -> np.ndarray:
        """A noisy measurement of the current outputs."""
        y = self.model.output(self.x) + self._offset
        if np.any(self._std > 0):
            y = y + self._std * self._rng.standard_normal(y.shape[0])
        return y

    def make_step(self, u: Any) -> np.ndarray:
        """Apply ``u`` for one period; return the measurement at the end of it."""
        u = as_vector(u, "u", self.model.nu)
        x = self.x
        for _ in range(self.substeps):
            x = np.asarray(self._F(x0=x, u=u)["xf"]).reshape(-1)
            if self.projection is not None:
                x = self.projection(x)
        self.x = x
        self.t += self.dt
        return self.measure()
