"""The fallback ladder: accepted plan, else the previous plan shifted by one move, else hold."""

from __future__ import annotations

import numpy as np


class FallbackLadder:
    """The plan a controller applies from, one move per step.

    An accepted solver answer becomes the plan (rows: the moves of the control horizon). When
    a step has no accepted answer, the previous plan shifted by one move is used while it has
    more than one move left; after that the input is held (Δu = 0). ``absolute``: the rows are
    inputs (the NMPC's U) rather than moves Δu (the linear controller's).
    """

    __slots__ = ("_zero", "absolute", "nu", "plan")

    def __init__(self, nu: int, absolute: bool) -> None:
        self.nu = int(nu)
        self.absolute = bool(absolute)
        self._zero = np.zeros(self.nu)
        self.plan: np.ndarray | None = None

    def clear(self) -> None:
        """Drop the plan (the next step without an answer holds)."""
        self.plan = None

    def step(self, moves: np.ndarray | None, u_prev: np.ndarray) -> tuple[np.ndarray, str]:
        """The wanted input move now and its source (``"qp"``, ``"shifted_plan"``, ``"hold"``).

        ``moves``: the accepted answer's rows (None: no accepted answer this step).
        """
        if moves is not None:
            self.plan = moves
            source = "qp"
        elif self.plan is not None and self.plan.shape[0] > 1:
            self.plan = self.plan[1:]
            source = "shifted_plan"
        else:
            self.plan = None
            return self._zero.copy(), "hold"
        first = self.plan[0]
        return (first - u_prev if self.absolute else first.copy()), source


__all__ = ["FallbackLadder"]
