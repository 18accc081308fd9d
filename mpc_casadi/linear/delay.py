"""Input (actuator) delays as extra states of a discrete linear model."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel


def _delay_steps(steps: Any, nu: int) -> list[int]:
    """Per-input delays in samples (a scalar is repeated), each an integer ≥ 0."""
    values = [steps] * nu if np.ndim(steps) == 0 else list(np.asarray(steps).reshape(-1))
    if len(values) != nu:
        raise DimensionError(
            f"steps must be one integer or one per input ({nu}), got {len(values)}: {steps!r}"
        )
    out = []
    for v in values:
        if isinstance(v, (bool, np.bool_)) or not float(v).is_integer() or v < 0:
            raise ValidationError(f"input delays must be integers ≥ 0 (samples), got {steps!r}")
        out.append(int(v))
    return out


def with_input_delay(model: LinearModel, steps: Any) -> LinearModel:
    r"""Return ``model`` with the inputs delayed by whole samples, the delay line as states.

    Input j reaches the plant ``d_j`` samples after it is applied: with the delay states
    ``z_{j,1} … z_{j,d_j}`` (``z_{j,1}(k+1) = u_j(k)``, ``z_{j,i+1}(k+1) = z_{j,i}(k)``) the
    plant sees ``z_{j,d_j}`` instead of ``u_j``. The augmented state is ``[x; z]``; outputs are
    unchanged (the delay states are not measured), so the MPC controller and its observer — and
    the generated C — handle the delayed actuator as a bigger plant.

    Parameters
    ----------
    model
        Discrete linear model (``dt`` set).
    steps
        Delay in samples: one integer ≥ 0 for every input, or one per input. 0 everywhere
        returns an equivalent model (the same matrices).

    Returns
    -------
    LinearModel
        The delay-aware model, ``nx + Σ d_j`` states; the delay states are named
        ``"<input>_delay<i>"`` (i = 1 the newest), the other names are kept.

    Raises
    ------
    ValidationError
        If ``model`` is continuous or a delay is not an integer ≥ 0.
    DimensionError
        If ``steps`` has neither one entry nor one per input.

    """
    if not isinstance(model, LinearModel):
        raise ValidationError(f"model must be a LinearModel, got {type(model).__name__}")
    if not model.is_discrete:
        raise ValidationError("input delays in samples need a discrete model: discretize it first")
    nx, nu, ny = model.nx, model.nu, model.ny
    delays = _delay_steps(steps, nu)
    nz = sum(delays)
    n = nx + nz
    A = np.zeros((n, n))
    B = np.zeros((n, nu))
    A[:nx, :nx] = model.A
    names = list(model.state_names)
    offset = nx
    for j, d in enumerate(delays):
        if d == 0:
            B[:nx, j] = model.B[:, j]
            continue
        first, last = offset, offset + d - 1
        B[first, j] = 1.0
        for i in range(first + 1, last + 1):
            A[i, i - 1] = 1.0
        A[:nx, last] = model.B[:, j]
        names += [f"{model.input_names[j]}_delay{i}" for i in range(1, d + 1)]
        offset += d
    C = np.hstack([model.C, np.zeros((ny, nz))])
    return LinearModel(
        A, B, C, model.dt, tuple(names), model.input_names, model.output_names
    )
