"""Linear state-space models (continuous or discrete) and zero-order-hold discretisation."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .errors import DimensionError, ValidationError
from .validation import as_matrix, positive_float


@dataclass(frozen=True)
class LinearModel:
    """x⁺ = A x + B u (discrete, ``dt`` given) or ẋ = A x + B u (continuous, ``dt`` None); y = C x.

    Names are optional labels carried along for tables and plots.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    dt: float | None = None
    state_names: tuple[str, ...] = field(default=())
    input_names: tuple[str, ...] = field(default=())
    output_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        A = as_matrix(self.A, "A")
        if A.shape[0] != A.shape[1]:
            raise DimensionError(f"A must be square, got shape {A.shape}")
        nx = A.shape[0]
        B = as_matrix(np.atleast_2d(self.B) if np.ndim(self.B) == 1 else self.B, "B", (nx, None))
        C = as_matrix(np.atleast_2d(self.C), "C", (None, nx))
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)
        if self.dt is not None:
            object.__setattr__(self, "dt", positive_float(self.dt, "dt"))
        for attr, size, default in (
            ("state_names", nx, "x"),
            ("input_names", B.shape[1], "u"),
            ("output_names", C.shape[0], "y"),
        ):
            names = tuple(getattr(self, attr)) or tuple(f"{default}{i}" for i in range(size))
            if len(names) != size:
                raise ValidationError(f"{attr} must have {size} entries, got {len(names)}")
            object.__setattr__(self, attr, names)

    @property
    def nx(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def ny(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    @property
    def is_discrete(self) -> bool:
        """True when the model is discrete-time."""
        return self.dt is not None

    def discretize(self, dt: float) -> LinearModel:
        """Zero-order-hold discretisation with sample time ``dt`` (exact, matrix exponential).

        Raises
        ------
        ValidationError
            If the model is already discrete or ``dt`` is not positive.

        """
        if self.is_discrete:
            raise ValidationError(
                "model is already discrete (dt is set); discretize a continuous one"
            )
        dt = positive_float(dt, "dt")
        nx, nu = self.nx, self.nu
        blk = np.zeros((nx + nu, nx + nu))
        blk[:nx, :nx] = self.A
        blk[:nx, nx:] = self.B
        e = scipy.linalg.expm(blk * dt)
        return LinearModel(
            e[:nx, :nx],
            e[:nx, nx:],
            self.C,
            dt,
            self.state_names,
            self.input_names,
            self.output_names,
        )
