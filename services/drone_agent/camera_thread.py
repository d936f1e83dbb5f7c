"""The base of the cameras that a thread of their own feeds (an H.264 stream's receiver, the companion's capture
loop): their images arrive by themselves, so each is a :class:`~services.drone_agent.vehicle.StreamingCamera`, and
only the newest is kept (:class:`~shared.latest.Latest`) and given once."""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Generic, TypeVar

from services.drone_agent.vehicle import CameraImage
from shared.latest import Latest

T = TypeVar("T")


class ThreadedCamera(ABC, Generic[T]):
    """The field of view, the newest item its thread has set and the wait for it, and that thread's stop. A
    subclass starts the thread (``_start_thread``), which sets ``_newest``, and says how an item becomes an image."""

    def __init__(self, hfov_deg: float, newest: Latest[T]) -> None:
        self._hfov = hfov_deg
        self._newest = newest
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def hfov_deg(self) -> float:
        return self._hfov

    def wait_new(self, timeout_s: float) -> bool:
        return self._newest.wait_new(timeout_s)

    def read(self) -> CameraImage | None:
        item = self._newest.take(0.0)
        return None if item is None else self._image(item)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _start_thread(self, target: Callable[[], None], name: str) -> None:
        self._thread = threading.Thread(target=target, name=name, daemon=True)
        self._thread.start()

    @abstractmethod
    def _image(self, item: T) -> CameraImage:
        """The image of an item taken from ``_newest``; done on the reader's thread, so an item overwritten unread
        costs nothing."""
