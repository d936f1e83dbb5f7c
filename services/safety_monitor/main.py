"""Safety monitor: watches gestures and service liveliness, publishes its verdict at a steady rate.

The drone agent obeys any verdict other than nominal over every command, and treats silence from the
monitor as a lost link.
"""

from __future__ import annotations

import logging
import threading
import time

from pydantic import BaseModel, ConfigDict, Field

from services.safety_monitor.policy import SafetyPolicy, SafetyRules
from shared.bus import Bus, QoS
from shared.keys import Service, Topic
from shared.messages import Gesture, Safety, SafetyLevel, now_ns
from shared.service import ServiceContext

log = logging.getLogger("skyhand.safety")


class SafetySettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    rate_hz: float = Field(5.0, gt=0, le=50)
    rules: SafetyRules = Field(default_factory=SafetyRules)


Settings = SafetySettings


def run(ctx: ServiceContext, settings: SafetySettings, stop: threading.Event) -> None:
    policy = SafetyPolicy(settings.rules, started_s=time.monotonic())
    lock = threading.Lock()
    bus = Bus(ctx.bus, ctx.drone, Service.SAFETY_MONITOR, ctx.instance, stop)

    def on_gesture(g: Gesture) -> None:
        with lock:
            policy.on_gesture(g.gesture, g.score, time.monotonic())

    def watcher(service: Service):
        def on_change(instance: str, alive: bool) -> None:
            log.info("%s %s %s", service.value, instance, "up" if alive else "gone")
            with lock:
                policy.on_alive(service.value, instance, alive, time.monotonic())
        return on_change

    bus.subscribe(Topic.GESTURE, Gesture, on_gesture)
    bus.watch_alive(Service.VISION_WORKER, watcher(Service.VISION_WORKER))
    bus.watch_alive(Service.COMMANDER, watcher(Service.COMMANDER))
    publisher = bus.publisher(Topic.SAFETY, QoS.COMMAND)
    level, since = SafetyLevel.NOMINAL, now_ns()
    seq = 0
    period = 1.0 / settings.rate_hz
    log.info("safety monitor %s for drone %s", ctx.instance, ctx.drone)
    try:
        while not stop.wait(period):
            with lock:
                verdict = policy.evaluate(time.monotonic())
            if verdict.level != level:
                log.warning("safety: %s -> %s (%s)", level.value, verdict.level.value, verdict.reason)
                level, since = verdict.level, now_ns()
            now = now_ns()
            publisher.put(Safety(drone=ctx.drone, seq=seq, stamp_ns=now, sender=ctx.instance,
                                 level=verdict.level, reason=verdict.reason, since_ns=since))
            seq += 1
    finally:
        bus.close()
