"""Linear state-space models (continuous or discrete), ZOH discretisation, python-control bridge."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg

from mpc_casadi.core.errors import BackendNotAvailableError, DimensionError, ValidationError
from mpc_casadi.core.validation import as_matrix, positive_float

CONTROL_INSTALL_HINT = "pip install 'control>=0.10'"
"""How to install python-control, needed only by the conversions to and from it."""


def _control() -> Any:
    """Import python-control lazily (the core works without it)."""
    try:
        import control
    except ImportError as exc:
        raise BackendNotAvailableError(
            f"python-control is needed for this conversion; install it with: {CONTROL_INSTALL_HINT}"
        ) from exc
    return control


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

    # -- python-control bridge ------------------------------------------------------------------
    @classmethod
    def from_control(cls, sys: Any) -> LinearModel:
        """Convert a :class:`control.StateSpace` (continuous or discrete) into a LinearModel.

        The state, input and output labels of ``sys`` become the names. A continuous system
        (``dt == 0``) gives a continuous model (``dt=None``); a discrete one keeps its sample
        time. A transfer function is converted with :func:`control.ss` first.

        Raises
        ------
        ValidationError
            If ``sys`` is not a python-control LTI system, is discrete with an unspecified
            sample time (``dt=True``), or has a non-zero feed-through ``D`` (the MPC assumes
            ``y = C x``).
        BackendNotAvailableError
            If python-control is not installed.

        """
        ct = _control()
        if isinstance(sys, ct.TransferFunction):
            sys = ct.ss(sys)
        if not isinstance(sys, ct.StateSpace):
            raise ValidationError(
                f"expected a control.StateSpace (or TransferFunction), got {type(sys).__name__}"
            )
        D = np.asarray(sys.D, dtype=float)
        if D.size and np.any(D != 0):
            raise ValidationError(
                f"the system has a non-zero feed-through D = {D.tolist()}; the MPC assumes "
                "y = C x (D = 0): absorb D into the model (e.g. add an input state) first"
            )
        dt = sys.dt
        if dt is True:
            raise ValidationError(
                "the discrete system has an unspecified sample time (dt=True); give it a number"
            )
        dt_value = None if dt is None or dt == 0 else float(dt)
        return cls(
            np.asarray(sys.A, dtype=float),
            np.asarray(sys.B, dtype=float),
            np.asarray(sys.C, dtype=float),
            dt_value,
            tuple(sys.state_labels),
            tuple(sys.input_labels),
            tuple(sys.output_labels),
        )

    def to_control(self, name: str | None = None) -> Any:
        """Return the model as a :class:`control.StateSpace` (D = 0; ``dt = 0`` if continuous).

        Names are carried as state, input and output labels.

        Raises
        ------
        BackendNotAvailableError
            If python-control is not installed.

        """
        ct = _control()
        return ct.ss(
            self.A,
            self.B,
            self.C,
            np.zeros((self.ny, self.nu)),
            0 if self.dt is None else self.dt,
            states=list(self.state_names),
            inputs=list(self.input_names),
            outputs=list(self.output_names),
            name=name,
        )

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


def as_linear_model(value: Any, name: str = "plant") -> LinearModel:
    """Return ``value`` as a :class:`LinearModel` (a :class:`control.StateSpace` is converted).

    A LinearModel is returned unchanged; a python-control system goes through
    :meth:`LinearModel.from_control`. This is the single entry point where the toolkit accepts
    python-control systems.

    Raises
    ------
    ValidationError
        If ``value`` is neither (the message names ``name``), or a StateSpace with ``D ≠ 0``.

    """
    if isinstance(value, LinearModel):
        return value
    module = type(value).__module__ or ""
    if module.split(".")[0] == "control":
        return LinearModel.from_control(value)
    raise ValidationError(
        f"{name} must be a LinearModel, got {type(value).__name__} "
        "(a python-control StateSpace with D = 0 is accepted too)"
    )
