"""The identity every published message carries: drone, the publisher's own sequence number, and sender."""

from __future__ import annotations

import itertools
import threading
from typing import TypeVar

from shared.messages import Message

M = TypeVar("M", bound=Message)


class Stamp:
    """Stamps messages for one publisher: each gets the next sequence number of this stamp, from 0."""

    def __init__(self, drone: str, sender: str) -> None:
        self.drone = drone
        self.sender = sender
        self._seq = itertools.count()
        self._lock = threading.Lock()

    def __call__(self, message: M) -> M:
        with self._lock:
            seq = next(self._seq)
        return message.model_copy(update={"drone": self.drone, "seq": seq, "sender": self.sender})
