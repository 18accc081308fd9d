"""The innovation gate: initialisation on agreeing samples, rejection of jumps, re-acquisition."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

GATE_PASS, GATE_REJECT, GATE_REACQUIRE = 0, 1, 2


_all = np.logical_and.reduce  # (vector).all() without the method's Python wrapper


class InnovationGate:
    """A plausibility gate on the distance between a measurement and the estimator's prediction.

    See :class:`~mpc_casadi.FallbackSettings` (``max_innovation``, ``init_samples``,
    ``reacquire_after``). ``limit`` is one value per measured output (None: no gate).

    Before the estimator is initialised, a measurement passes once ``init_samples`` consecutive
    ones agree with each other within the gate. After that, a measurement passes when it is
    within the gate of the prediction; otherwise it is rejected, and after ``reacquire_after``
    consecutive rejected samples that agree with each other it is believed (re-acquisition).
    """

    __slots__ = ("_candidates", "_gated", "init_samples", "limit", "reacquire_after")

    def __init__(self, limit: np.ndarray | None, reacquire_after: int, init_samples: int) -> None:
        self.limit = limit
        self.reacquire_after = int(reacquire_after)
        self.init_samples = int(init_samples)
        self.reset()

    @property
    def enabled(self) -> bool:
        """False when the gate is disabled (every limit infinite)."""
        return self.limit is not None

    def reset(self) -> None:
        """Forget the candidate and the gated samples."""
        self._gated: list[np.ndarray] = []
        self._candidates: list[np.ndarray] = []

    def initial(self, y: np.ndarray) -> bool:
        """Before initialisation: True once ``init_samples`` consecutive samples agree."""
        limit = self.limit
        if limit is None:
            return True
        cands = self._candidates
        if cands and not np.all(np.abs(y - cands[-1]) <= limit):
            cands.clear()
        cands.append(y)
        if len(cands) >= self.init_samples:
            cands.clear()
            return True
        return False

    def check(self, y: np.ndarray, predicted: Callable[[], np.ndarray]) -> int:
        """``GATE_PASS``, ``GATE_REJECT`` or ``GATE_REACQUIRE`` for the measurement ``y``."""
        limit = self.limit
        if limit is None or _all(np.abs(y - predicted()) <= limit):
            if self._gated:
                self._gated = []
            return GATE_PASS
        gated = self._gated
        if gated and not np.all(np.abs(y - gated[-1]) <= limit):
            gated.clear()
        gated.append(y)
        if len(gated) >= self.reacquire_after:
            gated.clear()
            return GATE_REACQUIRE
        return GATE_REJECT

    def within(self, y: np.ndarray, predicted: np.ndarray, mask: np.ndarray) -> bool:
        """Partial measurement: the available outputs (``mask``) are within the gate."""
        if self.limit is None:
            return True
        return bool(np.all(np.abs(y[mask] - predicted[mask]) <= self.limit[mask]))


__all__ = ["GATE_PASS", "GATE_REACQUIRE", "GATE_REJECT", "InnovationGate"]
