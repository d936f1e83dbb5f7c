"""The MAVLink connection of the backend: pymavlink over UDP, TCP or serial, its receiver and heartbeat threads,
and the COMMAND_ACKs the actions wait for. Bad input (a bad CRC, an unknown message id, a message that does not
parse) is logged once per kind with what was wrong, and the receiver goes on.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from services.drone_agent.mavlink.sequences import MAV_RESULT_IN_PROGRESS, Step
from services.drone_agent.mavlink.view import VehicleView

log = logging.getLogger("skyhand.mavlink")

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4


class MavlinkLink:
    """Owns the pymavlink connection; ``on_message`` is called from the receiver thread for each good message."""

    def __init__(self, endpoint: str, baud: int, system_id: int, component_id: int, heartbeat_hz: float,
                 view: VehicleView, on_message: Callable[[Any, float], None] | None = None) -> None:
        self.endpoint, self.baud = endpoint, baud
        self.system_id, self.component_id = system_id, component_id
        self.heartbeat_hz = heartbeat_hz
        self.view = view
        self.on_message = on_message
        self.lock = threading.RLock()  # the view, the acks
        self._send_lock = threading.Lock()
        self._acks: dict[int, tuple[int, float]] = {}
        self._ack_arrived = threading.Condition(self.lock)
        self._conn: Any = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._logged: set[str] = set()

    def start(self) -> None:
        for name, target in (("mavlink-receiver", self._receive), ("mavlink-heartbeat", self._heartbeat)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._threads.clear()
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()

    @property
    def open(self) -> bool:
        return self._conn is not None and not self._stop.is_set()

    # ------------------------------------------------------------------ sending
    def send(self, build: Callable[[Any], None]) -> bool:
        """Calls ``build(conn.mav)`` under the send lock (pymavlink numbers and writes without a lock of its own)."""
        conn = self._conn
        if conn is None:
            return False
        with self._send_lock:
            try:
                build(conn.mav)
            except OSError as exc:
                self.once("send", f"sending failed: {exc}")
                return False
        return True

    def command(self, step: Step, timeout_s: float, attempts: int = 2) -> int | None:
        """Sends ``step`` as COMMAND_LONG and waits for its COMMAND_ACK (resent with the next confirmation number
        when none came in time); the ack's result, or None."""
        target = (self.view.system or 1, self.view.component or 1)
        for confirmation in range(attempts):
            sent_s = time.monotonic()
            with self.lock:
                self._acks.pop(step.command, None)
            self.send(_command_long(target, step, confirmation))
            result = self._wait_ack(step.command, sent_s, timeout_s / attempts)
            if result is not None:
                return result
        return None

    def _wait_ack(self, command: int, sent_s: float, timeout_s: float) -> int | None:
        deadline = sent_s + timeout_s
        with self._ack_arrived:
            while not self._stop.is_set():
                ack = self._acks.get(command)
                if ack is not None and ack[0] != MAV_RESULT_IN_PROGRESS:
                    return ack[0]
                left = deadline - time.monotonic()
                if left <= 0:
                    return ack[0] if ack is not None else None
                self._ack_arrived.wait(left)
        return None

    # ------------------------------------------------------------------ threads
    def _connect(self) -> Any:
        from pymavlink import mavutil

        while not self._stop.is_set():
            try:
                return mavutil.mavlink_connection(self.endpoint, baud=self.baud, source_system=self.system_id,
                                                  source_component=self.component_id, autoreconnect=True)
            except (OSError, ValueError) as exc:  # a serial device not there yet, a tcp peer not listening
                self.once(f"open {exc}", f"cannot open {self.endpoint}: {exc}; trying again")
                self._stop.wait(1.0)
        return None

    def _receive(self) -> None:
        self._conn = self._connect()
        while not self._stop.is_set() and self._conn is not None:
            try:
                msg = self._conn.recv_match(blocking=True, timeout=0.2)
            except Exception as exc:  # pymavlink raises on what it cannot frame at all; keep reading
                self.once(f"recv {type(exc).__name__}", f"unreadable MAVLink input: {exc}")
                continue
            if msg is not None:
                self._take(msg)

    def _take(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = getattr(msg, "reason", "bad data")
            self.once(f"bad {reason.split(':')[0]}", f"bad MAVLink data ignored: {reason}")
            return
        if kind.startswith("UNKNOWN_"):
            self.once(kind, f"unknown MAVLink message id {kind[8:]} ignored")
            return
        now = time.monotonic()
        try:
            with self.lock:
                if kind == "COMMAND_ACK":
                    self._acks[int(msg.command)] = (int(msg.result), now)
                    self._ack_arrived.notify_all()
                self.view.update(msg, now)
            if self.on_message is not None:
                self.on_message(msg, now)
        except Exception as exc:  # a field out of range, a type the view did not expect
            self.once(f"take {kind}", f"MAVLink {kind} not understood ({exc}): {msg}")

    def _heartbeat(self) -> None:
        while not self._stop.wait(1.0 / self.heartbeat_hz):
            self.send(lambda mav: mav.heartbeat_send(MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0,
                                                     MAV_STATE_ACTIVE))

    def once(self, kind: str, text: str) -> None:
        if kind not in self._logged:
            self._logged.add(kind)
            log.warning("%s (said once)", text)


def _command_long(target: tuple[int, int], step: Step, confirmation: int) -> Callable[[Any], None]:
    def build(mav: Any) -> None:
        mav.command_long_send(*target, step.command, confirmation, *step.params)
    return build
