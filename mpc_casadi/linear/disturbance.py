"""Measured disturbances: the plant's disturbance input matrix and its augmented form."""

from __future__ import annotations

from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.linear_model import LinearModel
from mpc_casadi.core.validation import as_matrix, to_float_array


def split_inputs(model: LinearModel, disturbance_inputs: Any) -> tuple[LinearModel, np.ndarray]:
    """Split the inputs of ``model`` into manipulated inputs and measured disturbances.

    Parameters
    ----------
    model
        Linear model whose ``B`` has a column per input (discrete for the controller; a
        continuous model is split the same way, discretise it before splitting so that the
        disturbance columns are discretised with the same zero-order hold).
    disturbance_inputs
        Indices or names (``model.input_names``) of the inputs that are measured disturbances
        (e.g. a known payload drop or a buoyancy change) rather than actuators.

    Returns
    -------
    plant : LinearModel
        The model with the manipulated inputs only (names carried).
    Bd : ndarray, shape (nx, nd)
        The disturbance input matrix, for ``MPCController(..., measured_disturbance=Bd)``.

    Raises
    ------
    ValidationError
        For an unknown or repeated input, or when no manipulated input would be left.

    """
    items = [disturbance_inputs] if isinstance(disturbance_inputs, (str, int)) else list(
        disturbance_inputs
    )
    idx = []
    for item in items:
        if isinstance(item, str):
            if item not in model.input_names:
                raise ValidationError(
                    f"unknown input {item!r}; the model's inputs are {list(model.input_names)}"
                )
            idx.append(model.input_names.index(item))
        elif isinstance(item, (int, np.integer)) and not isinstance(item, bool):
            if not 0 <= item < model.nu:
                raise ValidationError(f"input index {item} is outside 0 … {model.nu - 1}")
            idx.append(int(item))
        else:
            raise ValidationError(f"disturbance inputs are indices or names, got {item!r}")
    if len(set(idx)) != len(idx) or not idx:
        raise ValidationError(f"disturbance_inputs must be distinct and non-empty, got {items!r}")
    keep = [j for j in range(model.nu) if j not in idx]
    if not keep:
        raise ValidationError("every input is a disturbance: no manipulated input is left")
    plant = LinearModel(
        model.A,
        model.B[:, keep],
        model.C,
        model.dt,
        model.state_names,
        tuple(model.input_names[j] for j in keep),
        model.output_names,
    )
    return plant, model.B[:, idx].copy()


def disturbance_matrix(value: Any, plant: LinearModel) -> np.ndarray:
    """Validate a measured-disturbance input matrix ``Bd`` (nx × nd, finite) for ``plant``."""
    arr = to_float_array(value, "measured_disturbance")
    if arr.ndim == 1:
        arr = arr.reshape(-1, 1)
    if arr.ndim != 2 or arr.shape[0] != plant.nx or arr.shape[1] < 1:
        raise DimensionError(
            f"measured_disturbance must be an nx × nd matrix with nx = {plant.nx}, got shape "
            f"{np.shape(value)}"
        )
    return as_matrix(arr, "measured_disturbance", (plant.nx, None))


def augment_disturbance(plant: LinearModel, Bd: np.ndarray) -> np.ndarray:
    """The disturbance matrix of Wang's augmented model, ``B_da = [B_d; C B_d]``.

    In incremental form ``Δx(k+1) = A Δx(k) + B Δu(k) + B_d Δd(k)``, so the augmented state
    ``[Δx; y]`` moves by ``B_da Δd(k)``.
    """
    return np.vstack([Bd, plant.C @ Bd])
