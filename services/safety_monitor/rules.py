"""The safety monitor's failsafes (docs/safety.md rows 4 to 7) as rules of the shared safety vocabulary.

Each rule is pure: it reads the monitor's :class:`MonitorView` at a time and proposes a response or nothing;
the monitor's verdict is the most severe proposal (:func:`shared.safety.evaluate`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Final

from pydantic import BaseModel, ConfigDict, Field

from shared.keys import Service
from shared.safety import Fault, Proposal, Response, Rule
from shared.vocabulary import NO_HAND

# What the safety monitor detects, for the docs' table to be checked against.
DETECTED: Final[frozenset[Fault]] = frozenset({
    Fault.NO_VISION_WORKER, Fault.NO_COMMANDER, Fault.GESTURES_STALE, Fault.LOW_CONFIDENCE,
})
# The services whose liveliness the monitor watches, and the fault of each one's absence, by priority.
WATCHED: Final[dict[Service, Fault]] = {
    Service.VISION_WORKER: Fault.NO_VISION_WORKER,
    Service.COMMANDER: Fault.NO_COMMANDER,
}


class SafetyRules(BaseModel):
    model_config = ConfigDict(extra="forbid")

    gesture_stale_s: float = Field(0.8, gt=0, description="no gesture for this long: hover")
    low_confidence_s: float = Field(2.0, gt=0, description="hands seen but unsure for this long: hover")
    confidence_floor: float = Field(0.5, ge=0, le=1)
    service_lost_land_s: float = Field(10.0, gt=0, description="a lost service for this long: land")
    startup_grace_s: float = Field(5.0, ge=0, description="time for services to appear after start")


@dataclass
class MonitorView:
    """What the monitor knows, on its monotonic clock: which instances of each watched service are alive, since
    when a service has none, and when gestures came and how sure they were."""

    started_s: float
    startup_grace_s: float
    confidence_floor: float
    alive: dict[Service, set[str]] = field(default_factory=lambda: {service: set() for service in WATCHED})
    lost_since_s: dict[Service, float | None] = field(default_factory=dict)  # absent: never seen, never lost
    last_gesture_s: float | None = None
    unsure_since_s: float | None = None

    def on_alive(self, service: Service, instance: str, alive: bool, now_s: float) -> None:
        members = self.alive.setdefault(service, set())
        (members.add if alive else members.discard)(instance)
        if members:
            self.lost_since_s[service] = None
        elif self.lost_since_s.get(service) is None:
            never_seen = service not in self.lost_since_s
            # One never seen is missed from the start once the grace is over, whatever liveliness says later.
            self.lost_since_s[service] = self.started_s if never_seen and not self.in_grace(now_s) else now_s

    def on_gesture(self, gesture: str, score: float, now_s: float) -> None:
        self.last_gesture_s = now_s
        unsure = gesture != NO_HAND and score < self.confidence_floor
        if not unsure:
            self.unsure_since_s = None
        elif self.unsure_since_s is None:
            self.unsure_since_s = now_s

    def in_grace(self, now_s: float) -> bool:
        """Services are still expected to appear: one never seen is not missed yet."""
        return now_s - self.started_s < self.startup_grace_s

    def since(self, then_s: float | None, now_s: float) -> float | None:
        """When something last happened, for a rule that counts from it: ``then_s``, or, for what never happened,
        the monitor's start once the grace is over (None within it)."""
        if then_s is not None:
            return then_s
        return None if self.in_grace(now_s) else self.started_s


@dataclass
class ServiceLost:
    """Rows 4 and 5: no instance of ``service`` alive: hover at once, land once it lasts ``land_after_s``."""

    fault: Fault
    service: Service
    land_after_s: float

    def check(self, view: MonitorView, now_s: float) -> Proposal | None:
        if view.alive.get(self.service):
            return None
        since = view.since(view.lost_since_s.get(self.service), now_s)  # never seen: missed from the start
        if since is None:
            return None
        lost_for = now_s - since
        if lost_for >= self.land_after_s:
            return Proposal(self.fault, Response.LAND, f"no {self.service.value} for {lost_for:.1f} s")
        return Proposal(self.fault, Response.HOVER, f"no {self.service.value} alive ({lost_for:.1f} s)")


@dataclass
class GesturesStale:
    """Row 6: no gesture for longer than ``stale_s`` (after the grace, counted from the start if none came)."""

    stale_s: float
    fault: Fault = Fault.GESTURES_STALE

    def check(self, view: MonitorView, now_s: float) -> Proposal | None:
        last = view.since(view.last_gesture_s, now_s)
        if last is None or now_s - last <= self.stale_s:
            return None
        return Proposal(self.fault, Response.HOVER, f"gestures stale ({now_s - last:.1f} s)")


@dataclass
class LowConfidence:
    """Row 7: hands seen, but every reading under the confidence floor, for ``unsure_s``."""

    unsure_s: float
    fault: Fault = Fault.LOW_CONFIDENCE

    def check(self, view: MonitorView, now_s: float) -> Proposal | None:
        if view.unsure_since_s is None or now_s - view.unsure_since_s < self.unsure_s:
            return None
        return Proposal(self.fault, Response.HOVER, f"low confidence for {now_s - view.unsure_since_s:.1f} s")


def monitor_rules(settings: SafetyRules) -> list[Rule[MonitorView]]:
    """The monitor's rules by priority (the first of equally severe proposals is the verdict's reason)."""
    lost: list[Rule[MonitorView]] = [ServiceLost(fault, service, settings.service_lost_land_s)
                                     for service, fault in WATCHED.items()]
    return [*lost, GesturesStale(settings.gesture_stale_s), LowConfidence(settings.low_confidence_s)]
