"""The fault-injection suite's rig: a whole stack as processes on loopback, a recorder that keeps when each message
arrived, the faults themselves, and the table of what each fault did.

Every wait here is bounded; every process is started by the rig and ended by its own pid.
"""

from __future__ import annotations

import json
import os
import random
import signal
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import msgpack

from services.launcher import Child, Launcher, free_port, wait_for_port
from shared import auth
from shared.bus import Bus
from shared.codec import encode
from shared.config import BusSettings
from shared.keys import Service, Topic
from shared.messages import (
    SCHEMA_VERSION,
    Action,
    Command,
    CommandAck,
    FlightState,
    Gesture,
    Message,
    Safety,
    ScenarioStatus,
    Telemetry,
    now_ns,
)
from shared.safety import Fault, SafetyLevel
from tests.waiting import wait_until

DRONE = "sky1"


@dataclass
class Row:
    """One line of the suite's table."""

    fault: str
    detect_s: float | None
    action: str
    result: str
    key: str = ""  # names the time to detect on bench/faults.py's key=value line

    def cells(self) -> tuple[str, str, str, str]:
        return (self.fault, "—" if self.detect_s is None else f"{self.detect_s * 1000:.0f} ms", self.action,
                self.result)


ROWS: list[Row] = []


def save(rows: Sequence[Row], path: Path) -> None:
    """The rows as JSON, for bench/faults.py."""
    path.write_text(json.dumps([asdict(r) for r in rows], indent=1))


def table(rows: Sequence[Row]) -> str:
    """The rows as a Markdown table (it is pasted into docs/safety.md as measured)."""
    head = ("fault", "time to detect", "action", "result")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r.cells()) + " |" for r in rows]
    return "\n".join(lines)


@dataclass
class Seen:
    """A message and when this process received it (monotonic seconds)."""

    t: float
    message: Any


@dataclass
class Alive:
    t: float
    service: Service
    instance: str
    alive: bool


class Recorder:
    """Listens on the drone's keys like any client and timestamps every arrival, so a fault's detection can be timed
    from the moment it was injected."""

    def __init__(self, endpoint: str, key_file: Path) -> None:
        self.lock = threading.Lock()
        self.seen: dict[str, list[Seen]] = {"telemetry": [], "safety": [], "ack": [], "command": [], "scenario": [],
                                           "gesture": []}
        self.alive: list[Alive] = []
        self.bus = Bus(BusSettings(connect=[endpoint], key_file=str(key_file)), DRONE, Service.RECORDER,
                       "fault-recorder")
        for topic, model, name in ((Topic.TELEMETRY, Telemetry, "telemetry"), (Topic.SAFETY, Safety, "safety"),
                                   (Topic.COMMAND_ACK, CommandAck, "ack"), (Topic.COMMAND, Command, "command"),
                                   (Topic.SCENARIO, ScenarioStatus, "scenario"), (Topic.GESTURE, Gesture, "gesture")):
            self.bus.subscribe(topic, model, self._keeper(name))
        for service in (Service.VISION_WORKER, Service.COMMANDER, Service.SAFETY_MONITOR, Service.DRONE_AGENT):
            self.bus.watch_alive(service, self._alive_keeper(service))

    def _keeper(self, name: str) -> Callable[[Message], None]:
        def keep(message: Message) -> None:
            with self.lock:
                self.seen[name].append(Seen(time.monotonic(), message))
        return keep

    def _alive_keeper(self, service: Service) -> Callable[[str, bool], None]:
        def keep(instance: str, alive: bool) -> None:
            with self.lock:
                self.alive.append(Alive(time.monotonic(), service, instance, alive))
        return keep

    def since(self, name: str, t0: float) -> list[Seen]:
        with self.lock:
            return [s for s in self.seen[name] if s.t >= t0]

    def first(self, name: str, t0: float, match: Callable[[Any], bool], timeout_s: float) -> Seen | None:
        """The first ``name`` message at or after ``t0`` that ``match``es, waiting up to ``timeout_s`` for it."""
        found: list[Seen] = []

        def look() -> bool:
            found[:] = [s for s in self.since(name, t0) if match(s.message)][:1]
            return bool(found)

        wait_until(look, timeout_s, 0.02)
        return found[0] if found else None

    def first_override(self, t0: float, level: SafetyLevel, fault: Fault | None, timeout_s: float) -> Seen | None:
        """The first message after ``t0`` showing the drone under ``level`` (for ``fault``): the safety monitor's
        verdict or the drone agent's telemetry, whichever came first."""
        deadline = time.monotonic() + timeout_s

        def verdict(m: Safety) -> bool:
            return m.level is level and (fault is None or m.fault is fault)

        def telemetry(m: Telemetry) -> bool:
            return m.safety_override is level and (fault is None or m.safety_fault is fault)

        while True:
            hits = [s for s in self.since("safety", t0) if verdict(s.message)]
            hits += [s for s in self.since("telemetry", t0) if telemetry(s.message)]
            if hits or time.monotonic() >= deadline:
                return min(hits, key=lambda s: s.t) if hits else None
            time.sleep(0.02)

    def gone(self, service: Service, instance: str, t0: float, timeout_s: float) -> float | None:
        """When ``instance``'s liveliness token went (monotonic), waiting up to ``timeout_s``."""
        def hit() -> list[Alive]:
            with self.lock:
                return [a for a in self.alive if a.t >= t0 and a.service is service and a.instance == instance
                        and not a.alive]

        wait_until(lambda: bool(hit()), timeout_s, 0.01)
        found = hit()
        return found[0].t if found else None

    def accepted_after(self, t0: float, timeout_s: float) -> Seen | None:
        """The first command the drone accepted after ``t0``: the flight goes on."""
        return self.first("ack", t0, lambda a: a.accepted, timeout_s)

    def last_telemetry(self) -> Telemetry | None:
        with self.lock:
            return self.seen["telemetry"][-1].message if self.seen["telemetry"] else None

    def close(self) -> None:
        self.bus.close()


@dataclass
class Stack:
    """Router, safety monitor, commander, one vision worker and the simulated drone agent, each its own process."""

    out: Path
    scenario: Path
    agent_sets: Sequence[str] = ()
    monitor_sets: Sequence[str] = ()
    launcher: Launcher = field(init=False)
    endpoint: str = field(init=False)
    key_file: Path = field(init=False)
    recorder: Recorder = field(init=False)

    def __post_init__(self) -> None:
        self.key_file = self.out / "keys" / f"{DRONE}.key"
        auth.write_key(self.key_file, auth.new_key(), overwrite=True)
        self.launcher = Launcher(log_dir=self.out / "logs",
                                 env={"SKYHAND_KEY_FILE": str(self.key_file), "PYTHONUNBUFFERED": "1"})
        port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{port}"
        try:
            self.launcher.start("router", ["router", "--listen", self.endpoint, "--log-level", "WARNING"])
            if not wait_for_port("127.0.0.1", port, 30.0):
                raise RuntimeError(f"the router did not listen on {self.endpoint} within 30 s")
            self.recorder = Recorder(self.endpoint, self.key_file)
            self.service("safety-monitor", "safety-monitor", "safety-1", *self.monitor_sets)
            self.service("commander", "commander", "commander-1")
            self.service("vision-worker", "vision-worker", "worker-1")
            # Stopped at the end with its drone maybe in the air: the suite does not wait for it to land.
            self.service("drone-agent", "drone-agent", "agent-1", "--scenario", str(self.scenario),
                         "--imagery", "landmark-templates", "--fps", "15", "--set", "land_on_stop_s=0",
                         *self.agent_sets)
        except BaseException:
            self.close()
            raise

    def service(self, name: str, role: str, instance: str, *extra: str) -> Child:
        return self.launcher.start(name, ["run", role, "--connect", self.endpoint, "--drone", DRONE,
                                          "--instance", instance, "--log-level", "WARNING", *extra])

    def child(self, name: str) -> Child:
        found = self.launcher.find(name)
        assert found is not None, name
        return found

    def running(self, names: Iterable[str]) -> dict[str, bool]:
        return {n: self.child(n).process.poll() is None for n in names}

    def log(self, name: str) -> str:
        path = self.child(name).log_path
        return path.read_text(errors="replace") if path and path.is_file() else ""

    def wait_flying(self, timeout_s: float = 60.0) -> bool:
        """Whether the drone is in the air and has accepted a move within ``timeout_s``."""
        return self.recorder.first("ack", 0.0, lambda a: a.accepted and a.name not in ("takeoff", "hover"),
                                   timeout_s) is not None

    def signal(self, name: str, sig: signal.Signals) -> float:
        """Sends ``sig`` to the named child; returns when (monotonic)."""
        t = time.monotonic()
        os.kill(self.child(name).process.pid, sig)
        return t

    def close(self) -> None:
        for child in self.launcher.children:  # a hung one would not see SIGTERM
            if child.process.poll() is None:
                os.kill(child.process.pid, signal.SIGCONT)
        if hasattr(self, "recorder"):
            self.recorder.close()
        self.launcher.stop_all()


def intruder_bus(endpoint: str, key_file: Path) -> Bus:
    """A client of the same router that is no part of the stack, signing with a key of its own."""
    auth.write_key(key_file, auth.new_key(), overwrite=True)
    return Bus(BusSettings(connect=[endpoint], key_file=str(key_file)), DRONE, Service.RECORDER, "intruder")


def forged_land(sender: str, seq: int) -> Command:
    t = now_ns()
    return Command(action=Action.LAND, name="land", drone=DRONE, seq=seq, sender=sender, stamp_ns=t, publish_ns=t)


def put_raw(bus: Bus, topic: Topic, payload: bytes) -> None:
    bus.session.put(bus.key(topic), payload)


def junk_payloads(rng: random.Random) -> list[bytes]:
    """Bytes that are no valid message in as many ways as the decoder has to refuse."""
    t = now_ns()
    return [
        rng.randbytes(rng.randint(0, 64)),
        b"",
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"schema_version": 99, "kind": "command"}),
        msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "nonsense"}),
        msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "command", "action": "land", "name": "land"}),
        msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "frame", "drone": DRONE, "stamp_ns": t,
                       "width": -1, "height": 2, "jpeg": b"\xff\xd8garbage", "publish_ns": t}),
        msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "telemetry", "drone": DRONE, "stamp_ns": -5}),
        encode(forged_land("other-drone-commander", 1).model_copy(update={"drone": "sky2"})),
    ]


def flood(bus: Bus, seconds: float, per_key_hz: float = 40.0, seed: int = 0) -> int:
    """Malformed messages on every key of the drone for ``seconds``; returns how many were sent."""
    rng = random.Random(seed)
    sent = 0
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        for topic in Topic:
            for payload in junk_payloads(rng)[: max(1, int(per_key_hz / 10))]:
                put_raw(bus, topic, payload)
                sent += 1
        time.sleep(0.1)
    return sent


def landed(t: Telemetry) -> bool:
    return t.flight_state is FlightState.LANDED
