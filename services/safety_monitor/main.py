"""Safety monitor: watches gestures and service liveliness, publishes its verdict at a steady rate.

The drone agent obeys any verdict other than nominal over every command, and treats silence from the
monitor as a lost link. The decisions are the policy's (policy.py, rules.py); this only wires it to a bus.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from pydantic import BaseModel, ConfigDict, Field

from services.safety_monitor.policy import SafetyPolicy
from services.safety_monitor.rules import WATCHED, SafetyRules
from shared.bus import Bus
from shared.keys import Service, Topic
from shared.messages import Gesture, now_ns
from shared.port import MessageBus, QoS
from shared.service import ServiceContext

log = logging.getLogger("skyhand.safety")


class SafetySettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(5.0, gt=0, le=50)
    rules: SafetyRules = Field(default_factory=SafetyRules)


Settings = SafetySettings


def run(ctx: ServiceContext, settings: SafetySettings, stop: threading.Event) -> None:
    # The startup grace runs from here: waiting for a router counts towards it.
    policy = SafetyPolicy(settings.rules, started_s=time.monotonic(), started_ns=now_ns())
    with Bus(ctx.bus, ctx.drone, Service.SAFETY_MONITOR, ctx.instance, stop) as bus:
        log.info("safety monitor %s for drone %s", ctx.instance, ctx.drone)
        serve(bus, policy, stop, 1.0 / settings.rate_hz)


def serve(bus: MessageBus, policy: SafetyPolicy, stop: threading.Event, period_s: float) -> None:
    """Publishes the verdict every ``period_s`` until ``stop`` is set. The bus delivers on its own threads: one
    lock keeps the policy's calls one at a time."""
    lock = threading.Lock()

    def on_gesture(gesture: Gesture) -> None:
        with lock:
            policy.on_gesture(gesture.gesture, gesture.score, time.monotonic())

    def watcher(service: Service) -> Callable[[str, bool], None]:
        def on_change(instance: str, alive: bool) -> None:
            log.info("%s %s %s", service.value, instance, "up" if alive else "gone")
            with lock:
                policy.on_alive(service, instance, alive, time.monotonic())
        return on_change

    bus.subscribe(Topic.GESTURE, Gesture, on_gesture)
    for service in WATCHED:
        bus.watch_alive(service, watcher(service))
    publisher = bus.publisher(Topic.SAFETY, QoS.COMMAND)
    while not stop.wait(period_s):
        with lock:
            verdict = policy.verdict(time.monotonic(), now_ns())
        publisher.put(verdict)
