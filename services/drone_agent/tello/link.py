"""The Tello's UDP sockets: the command port (one command in flight at a time, as a Tello handles them) and the
state port.

One worker thread sends everything: queued commands first (each waits for its reply or the time-out before the next
goes), else the newest ``rc`` (older ones are superseded, never queued), else, after ``keepalive_s`` of silence, a
keep-alive so that a Tello never lands itself (it does after 15 s without a command). Sends are spaced so that at
most ``max_rate_hz`` datagrams a second reach the vehicle in all. ``emergency`` alone skips the queue.
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable

from services.drone_agent.tello.protocol import TIMED_OUT, TelloReply, parse_reply

log = logging.getLogger("skyhand.tello.link")


class Pending:
    """A command sent or waiting to be: its reply once it came (or :data:`TIMED_OUT`)."""

    def __init__(self, command: str, timeout_s: float, on_done: Callable[[Pending], None] | None) -> None:
        self.command, self.timeout_s, self.on_done = command, timeout_s, on_done
        self.reply: TelloReply | None = None
        self._done = threading.Event()

    def wait(self, timeout_s: float) -> TelloReply | None:
        """The reply if it comes within ``timeout_s``, else None (the command may still be answered later)."""
        self._done.wait(timeout_s)
        return self.reply

    def finish(self, reply: TelloReply) -> None:
        self.reply = reply
        self._done.set()
        if self.on_done is not None:
            self.on_done(self)


class TelloLink:
    def __init__(self, host: str, command_port: int, bind: str, state_port: int, *, reply_timeout_s: float,
                 keepalive_s: float, max_rate_hz: float, rc_hz: float,
                 on_state: Callable[[bytes, int], None]) -> None:
        self.target = (host, command_port)
        self.reply_timeout_s, self.keepalive_s = reply_timeout_s, keepalive_s
        self._min_gap_s, self._rc_gap_s = 1.0 / max_rate_hz, 1.0 / min(rc_hz, max_rate_hz)
        self._on_state = on_state
        self.sent: deque[str] = deque(maxlen=200)  # what went out, newest last (tests and logs)
        self._commands = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._commands.bind((bind, 0))
        self._commands.settimeout(0.2)
        self._state = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._state.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._state.bind((bind, state_port))
        self._state.settimeout(0.2)
        self._queue: deque[Pending] = deque()
        self._rc: str | None = None
        self._rc_keepalive: str | None = None  # the rc to repeat as the keep-alive while flying
        self._wake = threading.Condition()
        self._replies: queue.Queue[bytes] = queue.Queue()
        self._last_send = 0.0
        self._last_rc = 0.0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, name=f"tello-{n}", daemon=True)
                         for n, f in (("send", self._send_loop), ("replies", self._reply_loop),
                                      ("state", self._state_loop))]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def close(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(timeout=2.0)
        self._commands.close()
        self._state.close()

    def request(self, command: str, timeout_s: float | None = None,
                on_done: Callable[[Pending], None] | None = None) -> Pending:
        """Queues ``command``; its reply (or the time-out) finishes the returned :class:`Pending`."""
        pending = Pending(command, timeout_s or self.reply_timeout_s, on_done)
        with self._wake:
            self._queue.append(pending)
            self._wake.notify()
        return pending

    def set_rc(self, command: str, repeat_as_keepalive: bool) -> None:
        """Sends ``command`` (an ``rc``) as soon as the rate allows, superseding one not yet sent."""
        with self._wake:
            self._rc = command
            self._rc_keepalive = command if repeat_as_keepalive else None
            self._wake.notify()

    def clear_rc(self) -> None:
        with self._wake:
            self._rc = None
            self._rc_keepalive = None

    def send_now(self, command: str) -> None:
        """Sends at once, past the queue and unanswered (``emergency``: the motors stop now, not after a reply)."""
        with self._wake:
            self._queue.clear()
            self._rc = self._rc_keepalive = None
        self._sendto(command)

    # ------------------------------------------------------------------ threads
    def _next(self) -> tuple[Pending | None, str | None]:
        """What to send next: a queued command, the newest rc, or a keep-alive; waits until one is due."""
        with self._wake:
            while not self._stop.is_set():
                now = time.monotonic()
                if self._queue:
                    return self._queue.popleft(), None
                if self._rc is not None and now - self._last_rc >= self._rc_gap_s:
                    rc, self._rc = self._rc, None
                    return None, rc
                if now - self._last_send >= self.keepalive_s:
                    if self._rc_keepalive is not None:
                        return None, self._rc_keepalive
                    return Pending("command", self.reply_timeout_s, None), None
                due = self._last_rc + self._rc_gap_s if self._rc is not None else self._last_send + self.keepalive_s
                self._wake.wait(max(0.005, min(due - now, 0.5)))
        return None, None

    def _send_loop(self) -> None:
        while not self._stop.is_set():
            pending, rc = self._next()
            gap = self._last_send + self._min_gap_s - time.monotonic()
            if gap > 0:
                time.sleep(gap)
            if rc is not None:
                self._last_rc = time.monotonic()
                self._sendto(rc)
            elif pending is not None:
                self._exchange(pending)

    def _exchange(self, pending: Pending) -> None:
        while not self._replies.empty():  # a reply that came after its command's time-out is no one's
            stray = self._replies.get_nowait()
            log.debug("late reply dropped: %r", stray)
        self._sendto(pending.command)
        try:
            reply = parse_reply(self._replies.get(timeout=pending.timeout_s))
        except queue.Empty:
            reply = TIMED_OUT
            log.warning("no reply to %r within %.1f s", pending.command, pending.timeout_s)
        pending.finish(reply)

    def _sendto(self, command: str) -> None:
        self._last_send = time.monotonic()
        self.sent.append(command)
        try:
            self._commands.sendto(command.encode(), self.target)
        except OSError as exc:  # no route (the Tello's Wi-Fi dropped): the time-out reports it
            log.debug("%r not sent: %s", command, exc)

    def _reply_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._commands.recv(1024)
            except TimeoutError:
                continue
            except OSError:
                return
            self._replies.put(data)

    def _state_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._state.recv(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            self._on_state(data, time.monotonic_ns())
