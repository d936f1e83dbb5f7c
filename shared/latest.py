"""A one-slot mailbox for whatever only its newest value matters for: a subscriber's frames, a camera's images.

A value not taken by the time the next one is set is overwritten, never queued, so a slow reader gets the newest
and never a stale one; and each value is taken once, so the same one is not handled twice.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")
K = TypeVar("K")


class Latest(Generic[T]):
    """A one-slot mailbox: ``set`` overwrites, ``take`` waits for something newer than last taken. One thread sets
    while one other reads (waits and takes)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._value: T | None = None
        self.overwritten = 0  # values replaced before anyone took them

    def set(self, value: T) -> None:
        with self._cond:
            if self._value is not None:
                self.overwritten += 1
            self._value = value
            self._cond.notify()

    def take(self, timeout_s: float) -> T | None:
        with self._cond:
            if self._value is None:
                self._cond.wait(timeout_s)
            value, self._value = self._value, None
            return value

    def wait_new(self, timeout_s: float) -> bool:
        """True once a value not yet taken is there (left there for ``take``); False after ``timeout_s`` without
        one. What a :class:`~services.drone_agent.vehicle.StreamingCamera` that keeps its images here answers."""
        with self._cond:
            return self._cond.wait_for(lambda: self._value is not None, timeout_s)


class Slots(Generic[K, T]):
    """One-slot mailboxes under one lock, one per key (a drone): ``put`` overwrites that key's slot, ``take`` hands
    out the slot that has waited longest, so one reader serves every key in turn however fast each one fills."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._slots: dict[K, T] = {}  # insertion order is the order the slots filled in
        self.overwritten: dict[K, int] = {}

    def put(self, key: K, value: T) -> None:
        with self._cond:
            if key in self._slots:
                self.overwritten[key] = self.overwritten.get(key, 0) + 1
            # An overwritten slot keeps its place in the turn (dict order): it has waited since its first value.
            self._slots[key] = value
            self._cond.notify()

    def take(self, timeout_s: float) -> tuple[K, T] | None:
        with self._cond:
            if not self._slots:
                self._cond.wait(timeout_s)
            if not self._slots:
                return None
            key = next(iter(self._slots))
            return key, self._slots.pop(key)

    def discard(self, key: K) -> None:
        with self._cond:
            self._slots.pop(key, None)
