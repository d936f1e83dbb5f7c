"""The safety monitor's one decision point: its rules (rules.py) on what it knows, arbitrated into a verdict.

The most severe proposal wins and its fault and reason are reported; a lost service escalates from hover to land
when the loss lasts long enough.
"""

from __future__ import annotations

import logging

from services.safety_monitor.rules import MonitorView, SafetyRules, monitor_rules
from shared.keys import Service
from shared.messages import Safety
from shared.safety import Proposal, SafetyLevel, evaluate

log = logging.getLogger("skyhand.safety")

ALL_CLEAR = "all clear"


class SafetyPolicy:
    """Liveliness and gestures in (monotonic seconds), the verdict out (:meth:`verdict`)."""

    def __init__(self, rules: SafetyRules | None = None, started_s: float = 0.0, started_ns: int = 0) -> None:
        self.settings = rules if rules is not None else SafetyRules()
        self.view = MonitorView(started_s, self.settings.startup_grace_s, self.settings.confidence_floor)
        self.rules = monitor_rules(self.settings)
        self.level = SafetyLevel.NOMINAL
        self.since_ns = started_ns  # when the level in force began (wall clock)

    def on_alive(self, service: Service, instance: str, alive: bool, now_s: float) -> None:
        self.view.on_alive(service, instance, alive, now_s)

    def on_gesture(self, gesture: str, score: float, now_s: float) -> None:
        self.view.on_gesture(gesture, score, now_s)

    def evaluate(self, now_s: float) -> Proposal | None:
        """The most severe of the rules' proposals (None: all clear)."""
        return evaluate(self.rules, self.view, now_s)

    def verdict(self, now_s: float, now_ns: int) -> Safety:
        """The verdict to publish: ``now_s`` on the monotonic clock for the rules, ``now_ns`` the wall clock's."""
        proposal = self.evaluate(now_s)
        level = proposal.response.level if proposal is not None else SafetyLevel.NOMINAL
        reason = proposal.reason if proposal is not None else ALL_CLEAR
        if level is not self.level:
            log.warning("safety: %s -> %s (%s)", self.level.value, level.value, reason)
            self.level, self.since_ns = level, now_ns
        return Safety(stamp_ns=now_ns, level=level, fault=proposal.fault if proposal is not None else None,
                      reason=reason, since_ns=self.since_ns)
