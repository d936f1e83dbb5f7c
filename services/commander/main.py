"""Commander: gestures in, at most one flight command per decision slot out.

The decisions are the pure core's (services/commander/core.py); this only wires it to a bus: subscribe, then
close a slot every ``slot_s`` and publish what the core returns.
"""

from __future__ import annotations

import logging
import threading
import time

from services.commander.core import Commander, Instant
from services.commander.settings import CommanderSettings
from shared.bus import Bus
from shared.keys import Service, Topic
from shared.messages import Command, Gesture, Telemetry
from shared.port import MessageBus, QoS
from shared.service import ServiceContext

log = logging.getLogger("skyhand.commander")

Settings = CommanderSettings


def run(ctx: ServiceContext, settings: CommanderSettings, stop: threading.Event) -> None:
    core = Commander(settings)  # a bad gesture map fails here, before any router is waited for
    with Bus(ctx.bus, ctx.drone, Service.COMMANDER, ctx.instance, stop) as bus:
        log.info("commander %s for drone %s: %.2f s slots, map %s", ctx.instance, ctx.drone, settings.slot_s,
                 settings.map_path or "default")
        serve(bus, core, stop, settings.slot_s)


def serve(bus: MessageBus, core: Commander, stop: threading.Event, slot_s: float) -> None:
    """Until ``stop`` is set. The bus delivers on its own threads: one lock keeps the core's calls, and the order of
    the commands they return, one at a time."""
    lock = threading.Lock()
    publisher = bus.publisher(Topic.COMMAND, QoS.COMMAND)

    def publish(commands: list[Command]) -> None:
        for command in commands:
            publisher.put(command)

    def on_gesture(gesture: Gesture) -> None:
        now = Instant.now()
        with lock:
            publish(core.on_gesture(gesture, now))

    def on_telemetry(telemetry: Telemetry) -> None:
        with lock:
            core.on_telemetry(telemetry)

    bus.subscribe(Topic.GESTURE, Gesture, on_gesture)
    bus.subscribe(Topic.TELEMETRY, Telemetry, on_telemetry)
    next_slot = time.monotonic() + slot_s
    try:
        while not stop.wait(max(0.0, next_slot - time.monotonic())):
            next_slot += slot_s
            with lock:
                publish(core.on_slot(Instant.now()))
    finally:
        core.finish()
