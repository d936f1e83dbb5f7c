"""Safety monitor: watches gestures and service liveliness, publishes its verdict at a steady rate and at once when
it changes.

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

    rate_hz: float = Field(5.0, gt=0, le=50, description="verdicts a second while nothing changes (the heartbeat)")
    # A change of verdict is published at once; a fault that shows only with time passing (gestures stale, a lost
    # service's land delay) is looked for this often, so it reaches the drone well within the hover budget.
    check_hz: float = Field(50.0, gt=0, le=200, description="how often the rules are evaluated")
    rules: SafetyRules = Field(default_factory=SafetyRules)


Settings = SafetySettings


def run(ctx: ServiceContext, settings: SafetySettings, stop: threading.Event) -> None:
    # The startup grace runs from here: waiting for a router counts towards it.
    policy = SafetyPolicy(settings.rules, started_s=time.monotonic(), started_ns=now_ns())
    with Bus(ctx.bus, ctx.drone, Service.SAFETY_MONITOR, ctx.instance, stop) as bus:
        log.info("safety monitor %s for drone %s", ctx.instance, ctx.drone)
        serve(bus, policy, stop, 1.0 / settings.rate_hz, 1.0 / settings.check_hz)


def serve(bus: MessageBus, policy: SafetyPolicy, stop: threading.Event, period_s: float,
          check_s: float | None = None) -> None:
    """Until ``stop`` is set: evaluates the rules every ``check_s`` (and at once when a service comes or goes),
    publishes the verdict when its level or fault changes, and otherwise every ``period_s``. The bus delivers on its
    own threads: one lock keeps the policy's calls one at a time."""
    check_s = period_s if check_s is None else min(check_s, period_s)
    lock = threading.Lock()
    changed = threading.Event()  # a liveliness change: evaluate now rather than at the next check

    def on_gesture(gesture: Gesture) -> None:
        with lock:
            policy.on_gesture(gesture.gesture, gesture.score, time.monotonic())

    def watcher(service: Service) -> Callable[[str, bool], None]:
        def on_change(instance: str, alive: bool) -> None:
            log.info("%s %s %s", service.value, instance, "up" if alive else "gone")
            with lock:
                policy.on_alive(service, instance, alive, time.monotonic())
            changed.set()
        return on_change

    bus.subscribe(Topic.GESTURE, Gesture, on_gesture)
    for service in WATCHED:
        bus.watch_alive(service, watcher(service))
    publisher = bus.publisher(Topic.SAFETY, QoS.COMMAND)
    last: tuple[object, object] | None = None
    next_beat = time.monotonic() + period_s
    while not stop.is_set():
        changed.wait(max(0.0, min(check_s, next_beat - time.monotonic())))
        changed.clear()
        if stop.is_set():
            break
        now = time.monotonic()
        with lock:
            verdict = policy.verdict(now, now_ns())
        if (verdict.level, verdict.fault) != last or now >= next_beat:
            publisher.put(verdict)
            last, next_beat = (verdict.level, verdict.fault), now + period_s
