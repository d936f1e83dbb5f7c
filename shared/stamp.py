"""The identity every published message carries: drone, the publisher's own sequence number, and sender."""

from __future__ import annotations

import itertools
import threading
import time
from typing import TypeVar

from shared.auth import needs_signature, sign
from shared.messages import Message

M = TypeVar("M", bound=Message)


class Stamp:
    """Stamps messages for one publisher: each gets the next sequence number of this stamp, from 0, and with a key
    the kinds that move the drone are signed (shared.auth)."""

    def __init__(self, drone: str, sender: str, key: bytes | None = None) -> None:
        self.drone = drone
        self.sender = sender
        self.key = key
        self._seq = itertools.count()
        self._signed_ns = 0
        self._lock = threading.Lock()

    def __call__(self, message: M) -> M:
        with self._lock:
            seq = next(self._seq)
            # Strictly increasing per sender, as a verifier requires, even if the wall clock steps back.
            signed_at = self._signed_ns = max(time.time_ns(), self._signed_ns + 1)
        stamped = message.model_copy(update={"drone": self.drone, "seq": seq, "sender": self.sender})
        if self.key is not None and needs_signature(stamped):
            return sign(stamped, self.key, signed_at)  # type: ignore[return-value]
        return stamped
