"""Which frames this worker handles when several workers serve one drone.

Workers see each other through liveliness, and through what they do: their gestures. With N workers taking part,
sorted by instance id, the worker ranked r takes the frames whose sequence number is r modulo N. A worker takes part
while its liveliness token is there and it answers: a gesture from it within ``stall_s`` (or it joined less than
``grace_s`` ago and has not had the time). A worker whose token goes (its process ended) or whose gestures stop (hung,
or its host's link cut: the token then stays for the whole Zenoh lease, about 12 s) leaves the plan, and the others
cover its frames from the next frame on; its next gesture brings it back. A worker never leaves its own plan. Pure:
the live workers, their results and the clock are given.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol


class FramePlan(Protocol):
    """Which of a drone's frames this worker reads: :class:`ShardPlan` (frames split between the drone's workers)
    or services/vision_worker/assignment.py's StickyPlan (each drone to one worker while it keeps up)."""

    def on_alive(self, instance: str, alive: bool) -> None: ...
    def on_result(self, instance: str, frame_seq: int | None = None) -> None: ...
    def on_frame(self, seq: int, fresh: bool = True) -> None: ...
    def mine(self, frame_seq: int) -> bool: ...

    @property
    def peers(self) -> list[str]: ...


class ShardPlan:
    def __init__(self, me: str, mode: str = "auto", *, stall_s: float | None = 0.3, grace_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if mode not in ("auto", "all"):
            raise ValueError("shard mode must be 'auto' (split frames between workers) or 'all'")
        self.me = me
        self.mode = mode
        self.stall_s = stall_s
        self.grace_s = grace_s
        self._clock = clock
        self._alive: dict[str, float] = {me: clock()}  # instance -> when its token appeared
        self._answered: dict[str, float] = {}  # instance -> when its last gesture arrived
        self._lock = threading.Lock()

    def on_alive(self, instance: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._alive.setdefault(instance, self._clock())
            elif instance != self.me:
                self._alive.pop(instance, None)
                self._answered.pop(instance, None)

    def on_result(self, instance: str, frame_seq: int | None = None) -> None:
        """A gesture from ``instance`` arrived: it answers."""
        with self._lock:
            self._answered[instance] = self._clock()

    def on_frame(self, seq: int, fresh: bool = True) -> None:
        """Every frame is split by its number alone: arrivals do not change the plan."""

    @property
    def peers(self) -> list[str]:
        """Every worker whose token is there, answering or not (for reports)."""
        with self._lock:
            return sorted(self._alive)

    @property
    def taking_part(self) -> list[str]:
        """The workers the frames are split between now."""
        now = self._clock()
        with self._lock:
            return sorted(w for w, joined in self._alive.items() if w == self.me or self._answers(w, joined, now))

    def _answers(self, worker: str, joined: float, now: float) -> bool:
        if self.stall_s is None:
            return True
        last = self._answered.get(worker)
        if last is not None and now - last <= self.stall_s:
            return True
        return last is None and now - joined <= self.grace_s

    def mine(self, frame_seq: int) -> bool:
        if self.mode == "all":
            return True
        workers = self.taking_part
        return frame_seq % len(workers) == workers.index(self.me)
