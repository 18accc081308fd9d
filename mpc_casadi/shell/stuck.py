"""Stuck-sensor detection: an output that repeats the same reading while the inputs move."""

from __future__ import annotations

import numpy as np

MOVE_TOL = 1e-6
"""An input "moves" in a step when some ``|Δu_i| > MOVE_TOL·(1 + |u_i|)``."""
SATURATION_TOL = 1e-9
"""An input "pushes" when it sits within this of its upper amplitude limit."""


_any = np.logical_or.reduce  # (vector).any() without the method's Python wrapper


class StuckSensorDetector:
    """Flags outputs that repeat one reading while the inputs move.

    An output is stuck when its reading has been bit-for-bit identical for ``after`` steps in a
    row while the applied input moved — or pushed at an upper amplitude limit, where the
    controller demands more motion than the actuator gives (a vehicle diving at full thrust) —
    in at least half of those steps. A live sensor with noise
    never repeats a float exactly; a frozen one (a hung driver, a stale bus word) does.
    ``after = 0`` disables the detector.
    """

    __slots__ = ("_any", "_last", "_move", "_moved", "_same", "_u_max", "after")

    def __init__(self, ny: int, after: int, u_max: np.ndarray | None = None) -> None:
        self.after = int(after)
        u_max = None if u_max is None else np.asarray(u_max, dtype=float)
        self._u_max = None if u_max is None or not np.isfinite(u_max).any() else u_max
        self._last = np.full(ny, np.nan)
        self._same = np.zeros(ny, dtype=int)
        self._moved = np.zeros(ny, dtype=int)
        self._move: tuple[np.ndarray, np.ndarray] | None = None
        self._any = False

    @property
    def enabled(self) -> bool:
        """True when the detector runs."""
        return self.after > 0

    def reset(self) -> None:
        """Forget the reading history."""
        self._last[:] = np.nan
        self._same[:] = 0
        self._moved[:] = 0
        self._move = None
        self._any = False

    def input_moved(self, du: np.ndarray, u: np.ndarray) -> None:
        """Tell the detector the move applied in the step that just ended (not modified later).

        Only stored: :meth:`update` evaluates it when a reading repeats.
        """
        self._move = (du, u)

    def _moving(self) -> bool:
        if self._move is None:
            return False
        du, u = self._move
        move = bool(np.any(np.abs(du) > MOVE_TOL * (1.0 + np.abs(u))))
        if not move and self._u_max is not None:
            move = bool(np.any(u >= self._u_max - SATURATION_TOL))
        return move

    def update(self, y: np.ndarray | None) -> bool:
        """Feed the step's reading (None: no valid reading); True when an output is stuck."""
        if y is None:
            return False
        same = y == self._last
        self._last[:] = y
        if not _any(same):  # the usual case: a live sensor
            if self._any:
                self._same[:] = 0
                self._moved[:] = 0
                self._any = False
            return False
        self._any = True
        self._same = np.where(same, self._same + 1, 0)
        self._moved = np.where(same, self._moved + self._moving(), 0)
        return bool(np.any((self._same >= self.after - 1) & (2 * self._moved >= self.after - 1)))


__all__ = ["MOVE_TOL", "StuckSensorDetector"]
