"""The commander's failsafes (docs/safety.md rows 8, 9, 11, 13 and 14) as rules of the shared safety vocabulary.

The slot rules look at one closed slot (:class:`SlotView`) and the commander weighs their proposals with
:func:`shared.safety.evaluate`: the range recovery's approach outweighs the hold of an unclear or rejected slot,
and the range guard's refusal holds back the command the slot decided. The rate cap is checked on each command
just before it is sent.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Final

from services.commander.mapping import CommandSpec
from services.commander.range_guard import RangeGuard
from services.commander.recovery import RangeRecovery, VehicleView
from services.commander.voting import Decision
from shared.messages import Command
from shared.safety import Fault, Proposal, RateLimiter, Response, Rule

# What the commander detects, for the docs' table to be checked against.
DETECTED: Final[frozenset[Fault]] = frozenset({
    Fault.UNCLEAR_SLOT, Fault.REJECTED_GESTURE, Fault.COMMAND_FLOOD, Fault.RANGE_LIMIT, Fault.OUT_OF_REACH,
})


@dataclass(frozen=True, slots=True)
class SlotView:
    """One closed slot as the rules see it."""

    decision: Decision
    spec: CommandSpec | None  # what the slot's gesture means in the current flight state (None: no command)
    vehicle: VehicleView | None  # from the latest telemetry (None: none heard yet)

    @property
    def commanded(self) -> bool:
        """The slot decided a gesture that is a command now."""
        return self.spec is not None


class UnclearSlot:
    """Row 8: no gesture won the slot. Never a command; a running move is stopped."""

    fault = Fault.UNCLEAR_SLOT

    def check(self, view: SlotView, now_s: float) -> Proposal | None:
        if view.decision.gesture is not None:
            return None
        return Proposal(self.fault, Response.HOVER, f"unclear slot: {view.decision.reason}")


class RejectedGesture:
    """Row 9: a rejection class (``other``, no hand: the gesture map's ``rejection``) won the slot."""

    fault = Fault.REJECTED_GESTURE

    def __init__(self, rejection: Iterable[str]) -> None:
        self.rejection = frozenset(rejection)

    def check(self, view: SlotView, now_s: float) -> Proposal | None:
        gesture = view.decision.gesture
        if gesture is None or gesture not in self.rejection:
            return None
        return Proposal(self.fault, Response.HOVER, f"{gesture!r} won the slot: never a command")


class RangeLimit:
    """Row 13: the range guard refuses a move away from an operator at the edge of recognition range."""

    fault = Fault.RANGE_LIMIT

    def __init__(self, guard: RangeGuard) -> None:
        self.guard = guard

    def check(self, view: SlotView, now_s: float) -> Proposal | None:
        if view.spec is None or not self.guard.refuses(view.spec):
            return None
        return Proposal(self.fault, Response.REFUSE,
                        f"{view.spec.name} refused: the operator is about {self.guard.estimate_m:.1f} m away, "
                        f"at the reliable range limit ({self.guard.max_range_m:g} m)")


class OutOfReach:
    """Row 14: the range recovery flies a drone out of reach of the operator's gestures back towards them
    (APPROACH), and holds once it is within reach again (HOVER).

    The recovery keeps its own clock of the slots: check each slot once. ``move`` is what it asked for then."""

    fault = Fault.OUT_OF_REACH

    def __init__(self, recovery: RangeRecovery) -> None:
        self.recovery = recovery
        self.move: CommandSpec | None = None

    def check(self, view: SlotView, now_s: float) -> Proposal | None:
        self.move = self.recovery.on_slot(now_s, view.commanded, view.vehicle)
        if self.move is None or view.vehicle is None:
            return None
        distance = view.vehicle.distance_m
        if self.move.is_move:
            return Proposal(self.fault, Response.APPROACH,
                            f"no command understood for {self.recovery.after_s:g} s with the drone {distance:.1f} m "
                            "from the operator")
        return Proposal(self.fault, Response.HOVER, f"back within reach, {distance:.1f} m from the operator")


class CommandFlood:
    """Row 11: at most ``max_per_s`` commands sent in any one second.

    A command that passes is counted: check each one once, just before it is sent."""

    fault = Fault.COMMAND_FLOOD

    def __init__(self, max_per_s: int) -> None:
        self.max_per_s = max_per_s
        self._limiter = RateLimiter(max_per_s)

    def check(self, view: Command, now_s: float) -> Proposal | None:
        if self._limiter.allow(round(now_s * 1e9)):
            return None
        return Proposal(self.fault, Response.REFUSE, f"rate cap {self.max_per_s}/s reached: {view.name} not sent")


def slot_rules(rejection: Iterable[str], guard: RangeGuard | None,
               out_of_reach: OutOfReach | None) -> list[Rule[SlotView]]:
    """The rules on a closed slot, by priority: the recovery's arrival hold is the one sent when a slot is also
    unclear (the first of equals wins)."""
    rules: list[Rule[SlotView]] = []
    if out_of_reach is not None:
        rules.append(out_of_reach)
    rules += [UnclearSlot(), RejectedGesture(rejection)]
    if guard is not None:
        rules.append(RangeLimit(guard))
    return rules
