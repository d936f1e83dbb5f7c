"""The safety monitor's rules, as one pure decision point.

Every rule proposes a level; the most severe wins and its reason is reported. Levels escalate from
hover to land when a loss lasts long enough.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pydantic import BaseModel, ConfigDict, Field

from shared.messages import SafetyLevel
from shared.vocabulary import NO_HAND

_SEVERITY = {SafetyLevel.NOMINAL: 0, SafetyLevel.HOVER: 1, SafetyLevel.RETURN_HOME: 2, SafetyLevel.LAND: 3}


class SafetyRules(BaseModel):
    model_config = ConfigDict(extra="forbid")

    gesture_stale_s: float = Field(0.8, gt=0, description="no gesture for this long: hover")
    low_confidence_s: float = Field(2.0, gt=0, description="hands seen but unsure for this long: hover")
    confidence_floor: float = Field(0.5, ge=0, le=1)
    service_lost_land_s: float = Field(10.0, gt=0, description="a lost service for this long: land")
    startup_grace_s: float = Field(5.0, ge=0, description="time for services to appear after start")


@dataclass(frozen=True)
class Verdict:
    level: SafetyLevel
    reason: str


@dataclass
class _Loss:
    since_s: float | None = None


@dataclass
class SafetyPolicy:
    rules: SafetyRules = field(default_factory=SafetyRules)
    started_s: float = 0.0
    _alive: dict[str, set[str]] = field(default_factory=lambda: {"vision-worker": set(), "commander": set()})
    _lost_since: dict[str, float | None] = field(default_factory=dict)
    _last_gesture_s: float | None = None
    _unsure_since_s: float | None = None

    def on_alive(self, service: str, instance: str, alive: bool, now_s: float) -> None:
        members = self._alive.setdefault(service, set())
        (members.add if alive else members.discard)(instance)
        if members:
            self._lost_since[service] = None
        elif self._lost_since.get(service) is None:
            self._lost_since[service] = now_s

    def on_gesture(self, gesture: str, score: float, now_s: float) -> None:
        self._last_gesture_s = now_s
        unsure = gesture != NO_HAND and score < self.rules.confidence_floor
        if not unsure:
            self._unsure_since_s = None
        elif self._unsure_since_s is None:
            self._unsure_since_s = now_s

    def evaluate(self, now_s: float) -> Verdict:
        verdicts = [Verdict(SafetyLevel.NOMINAL, "all clear")]
        in_grace = now_s - self.started_s < self.rules.startup_grace_s
        for service, members in self._alive.items():
            if members:
                continue
            since = self._lost_since.get(service)
            if since is None:
                if in_grace:
                    continue
                since = self._lost_since[service] = self.started_s
            lost_for = now_s - since
            if lost_for >= self.rules.service_lost_land_s:
                verdicts.append(Verdict(SafetyLevel.LAND, f"no {service} for {lost_for:.1f} s"))
            else:
                verdicts.append(Verdict(SafetyLevel.HOVER, f"no {service} alive ({lost_for:.1f} s)"))
        last = self._last_gesture_s if self._last_gesture_s is not None else (
            None if in_grace else self.started_s)
        if last is not None and now_s - last > self.rules.gesture_stale_s:
            verdicts.append(Verdict(SafetyLevel.HOVER, f"gestures stale ({now_s - last:.1f} s)"))
        if self._unsure_since_s is not None and now_s - self._unsure_since_s >= self.rules.low_confidence_s:
            verdicts.append(Verdict(SafetyLevel.HOVER,
                                    f"low confidence for {now_s - self._unsure_since_s:.1f} s"))
        return max(verdicts, key=lambda v: _SEVERITY[v.level])
