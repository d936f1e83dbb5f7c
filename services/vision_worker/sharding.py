"""Which frames this worker handles when several workers serve one drone.

Workers see each other through liveliness. With N workers alive, sorted by instance id, the worker
ranked r takes the frames whose sequence number is r modulo N; when one leaves, the rest cover its
frames from the next frame on. Pure: the set of live workers is given.
"""

from __future__ import annotations

import threading


class ShardPlan:
    def __init__(self, me: str, mode: str = "auto") -> None:
        if mode not in ("auto", "all"):
            raise ValueError("shard mode must be 'auto' (split frames between workers) or 'all'")
        self.me = me
        self.mode = mode
        self._peers: set[str] = {me}
        self._lock = threading.Lock()

    def on_alive(self, instance: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._peers.add(instance)
            elif instance != self.me:
                self._peers.discard(instance)

    @property
    def peers(self) -> list[str]:
        with self._lock:
            return sorted(self._peers)

    def mine(self, frame_seq: int) -> bool:
        if self.mode == "all":
            return True
        peers = self.peers
        return frame_seq % len(peers) == peers.index(self.me)
