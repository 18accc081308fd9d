"""Robust multi-stage NMPC: a scenario tree over discrete values of uncertain parameters."""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpc_casadi.core.errors import DimensionError, ValidationError
from mpc_casadi.core.validation import positive_int, to_float_array


@dataclass(frozen=True)
class ScenarioTree:
    """Branching over uncertain parameter values for the first ``n_robust`` intervals.

    Every combination of the listed values (the Cartesian product, the first combination
    first) is one branch; the tree branches on each of the first ``n_robust`` intervals and the
    parameters then keep the last branch's value, giving ``M**n_robust`` scenarios (M
    combinations). The inputs are non-anticipative: scenarios that share their branches up to
    an interval share its input, so the first move is common and is the one applied. Each
    scenario's cost is weighted by the product of its branch weights (equal by default).

    Parameters
    ----------
    values
        Mapping from a parameter name (``Model.parameter_names``) or index to its values.
    n_robust
        Robust horizon (≥ 1).
    weights
        One weight per combination (None: equal); normalised to sum to 1.

    """

    values: Mapping[Any, Any]
    n_robust: int = 1
    weights: Any = None

    def __post_init__(self) -> None:
        if not isinstance(self.values, Mapping) or not self.values:
            raise ValidationError("values must be a non-empty mapping of parameter -> values")
        positive_int(self.n_robust, "n_robust")
        vals = {}
        for key, v in self.values.items():
            arr = np.atleast_1d(to_float_array(v, f"values[{key!r}]")).reshape(-1)
            if arr.size == 0 or not np.all(np.isfinite(arr)):
                raise ValidationError(f"values[{key!r}] must be finite and non-empty")
            vals[key] = arr
        object.__setattr__(self, "values", vals)
        n = self.n_combinations
        if self.weights is not None:
            w = np.atleast_1d(to_float_array(self.weights, "weights")).reshape(-1)
            if w.shape[0] != n:
                raise DimensionError(f"weights must have {n} entries (one per combination)")
            if not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
                raise ValidationError("weights must be finite, ≥ 0 and not all zero")
            object.__setattr__(self, "weights", w / w.sum())

    @property
    def n_combinations(self) -> int:
        """Number of branches at each branching interval."""
        return int(np.prod([v.size for v in self.values.values()]))

    @property
    def n_scenarios(self) -> int:
        """Number of scenarios (leaves of the tree)."""
        return self.n_combinations ** self.n_robust

    def columns(self, parameter_names: tuple[str, ...]) -> list[int]:
        """Indices of the uncertain parameters in the model's parameter vector."""
        cols = []
        n_p = len(parameter_names)
        for key in self.values:
            if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
                if not 0 <= key < n_p:
                    raise ValidationError(f"parameter index {key} not in [0, {n_p})")
                cols.append(int(key))
            elif key in parameter_names:
                cols.append(parameter_names.index(key))
            else:
                raise ValidationError(f"unknown parameter {key!r}; the model has "
                                      f"{list(parameter_names)}")
        if len(set(cols)) != len(cols):
            raise ValidationError("a parameter is listed twice")
        return cols

    def combinations(self) -> np.ndarray:
        """``(M, n_uncertain)`` parameter values of every branch."""
        return np.array(list(itertools.product(*self.values.values())), dtype=float)

    def scenarios(self) -> list[tuple[tuple[int, ...], float]]:
        """Every scenario as its branch codes (one per branching interval) and its weight."""
        M = self.n_combinations
        w = np.full(M, 1.0 / M) if self.weights is None else self.weights
        out = []
        for codes in itertools.product(range(M), repeat=self.n_robust):
            out.append((tuple(codes), float(np.prod([w[c] for c in codes]))))
        return out


__all__ = ["ScenarioTree"]
