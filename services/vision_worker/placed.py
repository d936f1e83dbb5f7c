"""Which frames a worker reads while the drone agent places recognition (shared.messages.Offload), over whichever
plan splits them (sharding.py's ShardPlan, assignment.py's StickyPlan).

The placement names the workers on the companion and says whether recognition runs there. Those read no frame while
it runs on the edge and every frame while it runs on board; the edge's workers keep to their plan either way (their
answers are how the agent measures the link, and the commander counts a frame read twice once). Each side's plan
counts only its own side's answers, so a companion worker reading every frame does not take the edge workers' frames
from them, and one reading none is not waited for. A placement not heard for ``placement_s`` is forgotten: the plan
alone decides again, as without an agent that places. Pure: the placement and the clock are given.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Collection

from services.vision_worker.sharding import FramePlan


class PlacedPlan:
    def __init__(self, me: str, plan: FramePlan, *, placement_s: float = 3.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.me = me
        self.plan = plan
        self.placement_s = placement_s
        self._clock = clock
        self._placement: tuple[bool, frozenset[str], float] | None = None  # onboard now, the onboard ones, heard at
        self._lock = threading.Lock()

    def on_placement(self, onboard: bool, onboard_workers: Collection[str]) -> None:
        """The drone agent's placement: recognition on the companion (``onboard``) or not, and who is there."""
        with self._lock:
            self._placement = (onboard, frozenset(onboard_workers), self._clock())

    def placement(self) -> tuple[bool, frozenset[str]] | None:
        """The placement in force (None: none heard lately)."""
        with self._lock:
            if self._placement is None or self._clock() - self._placement[2] > self.placement_s:
                return None
            return self._placement[0], self._placement[1]

    def on_alive(self, instance: str, alive: bool) -> None:
        self.plan.on_alive(instance, alive)

    def on_result(self, instance: str, frame_seq: int | None = None) -> None:
        placement = self.placement()
        if placement is None or (instance in placement[1]) == (self.me in placement[1]):
            self.plan.on_result(instance, frame_seq)

    def on_frame(self, seq: int, fresh: bool = True) -> None:
        self.plan.on_frame(seq, fresh)

    def mine(self, frame_seq: int) -> bool:
        placement = self.placement()
        if placement is not None and self.me in placement[1]:
            return placement[0]  # on the companion: every frame while recognition runs there, none otherwise
        return self.plan.mine(frame_seq)

    @property
    def peers(self) -> list[str]:
        return self.plan.peers
