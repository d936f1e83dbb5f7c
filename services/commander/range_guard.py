"""Do not fly away from the operator past the distance at which their gestures are still read reliably.

Why: beyond that range the hand is too small to read, so the drone would hover out there, out of reach of every
command but the failsafes. The vision workers estimate the operator's distance from the hand's size
(`Gesture.operator_distance_m`); the guard keeps the median of the recent estimates and refuses moves that take
the drone farther away once it is at the limit. Moves back, sideways, up and down, and every one-shot command
stay allowed: they never make the drone harder to command.
"""

from __future__ import annotations

import statistics
from collections import deque

from services.commander.mapping import CommandSpec


class RangeGuard:
    def __init__(self, max_range_m: float, window: int = 30) -> None:
        if max_range_m <= 0 or window < 1:
            raise ValueError("max_range_m must be positive and window at least 1")
        self.max_range_m = max_range_m
        self._estimates: deque[float] = deque(maxlen=window)

    def observe(self, distance_m: float | None) -> None:
        """One frame's estimate (None: no hand in that frame, which says nothing about the distance)."""
        if distance_m is not None and distance_m > 0:
            self._estimates.append(distance_m)

    @property
    def estimate_m(self) -> float | None:
        """Median of the recent estimates: one misplaced box must not stop or release the drone."""
        return statistics.median(self._estimates) if self._estimates else None

    def refuses(self, spec: CommandSpec) -> bool:
        """True for a move away from the operator while they are at or past the reliable range."""
        estimate = self.estimate_m
        moves_away = spec.is_move and spec.velocity_mps[0] > 0.0  # the operator's frame: +x is away from them
        return moves_away and estimate is not None and estimate >= self.max_range_m
