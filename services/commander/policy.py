"""From slot decisions to flight commands: the map, latching of one-shot commands, moves and their stop."""

from __future__ import annotations

from dataclasses import dataclass

from services.commander.mapping import CommandSpec, GestureMap
from services.commander.voting import Decision
from shared.messages import Action, FlightState
from shared.safety import Proposal

HOLD = CommandSpec(name="hold", action=Action.HOVER)


@dataclass(frozen=True)
class Order:
    """What the commander will send: a command spec, how long a move lasts, and the slot behind it."""

    spec: CommandSpec
    duration_s: float
    decision: Decision


class CommandPolicy:
    """Turns one decision per slot into at most one command.

    - Moves are re-sent every slot while the gesture holds and last a little longer than a slot, so
      a held gesture flies smoothly and a released one stops within a slot.
    - One-shot commands (take-off, land) fire once; the gesture that fired one is latched until the
      operator shows something else, so a thumbs-up held through take-off does not become "up".
    - An unclear or rejected slot after a move sends "hold" (hover) at once instead of waiting for
      the move to run out. So does a slot the commander's rules rule on (services/commander/rules.py, such as
      the range guard refusing a move away from the operator): its own command is not sent.
    - Stopping does not wait for the slot to close: once ``early_stop_frames`` frames in a row stop
      showing the moving gesture, :meth:`on_vote` asks for "hold" straight away. Starting a move needs
      a whole slot of evidence; stopping one is always safe, so it may be quick.
    """

    def __init__(self, gesture_map: GestureMap, slot_s: float = 1.0, move_overlap: float = 1.2,
                 early_stop_frames: int = 6) -> None:
        self.map = gesture_map
        self.ruled_by: Proposal | None = None  # the rules' ruling the last slot's order followed (None: its own)
        self.slot_s = slot_s
        self.move_overlap = move_overlap
        self.early_stop_frames = early_stop_frames
        self._latched: str | None = None
        self._last: CommandSpec | None = None
        self._moving_gesture: str | None = None
        self._disagreeing = 0
        self._let_go: str | None = None  # stopped early in this slot: its majority must not restart it

    def on_vote(self, gesture: str) -> CommandSpec | None:
        """Per frame, between slot decisions: "hold" when a move has clearly been let go of."""
        if self._moving_gesture is None or self.early_stop_frames <= 0:
            return None
        self._disagreeing = 0 if gesture == self._moving_gesture else self._disagreeing + 1
        if self._disagreeing < self.early_stop_frames:
            return None
        self._let_go, self._moving_gesture = self._moving_gesture, None
        self._last = HOLD
        return HOLD

    def on_slot(self, decision: Decision, flight_state: FlightState, ruling: Proposal | None = None) -> Order | None:
        """The slot's order. ``ruling``: what the commander's rules decided of this slot, if anything (the most
        severe proposal); it holds the slot's own command back and stops a running move."""
        gesture = decision.gesture
        self.ruled_by = None
        let_go, self._let_go = self._let_go, None
        if gesture is not None and gesture == let_go:
            return None
        if gesture != self._latched:
            self._latched = None
        if self._latched is not None:  # still showing the gesture that fired a one-shot command
            return self._stop_if_moving(decision)
        spec = self.map.command_for(gesture, flight_state) if gesture is not None else None
        if spec is not None and not self._applies(spec, flight_state):
            return None
        if ruling is not None or spec is None:
            self.ruled_by = ruling
            return self._stop_if_moving(decision)
        if spec.is_one_shot:
            self._latched = gesture
        elif spec.action is Action.HOVER and self._last == spec:
            return None  # already hovering on the operator's request
        self._last = spec
        self._moving_gesture, self._disagreeing = (gesture, 0) if spec.is_move else (None, 0)
        duration = self.slot_s * self.move_overlap if spec.is_move else 0.0
        return Order(spec, duration, decision)

    def _stop_if_moving(self, decision: Decision) -> Order | None:
        self._moving_gesture = None
        if self._last is not None and self._last.is_move:
            self._last = HOLD
            return Order(HOLD, 0.0, decision)
        return None

    @staticmethod
    def _applies(spec: CommandSpec, flight_state: FlightState) -> bool:
        landed = flight_state is FlightState.LANDED
        if spec.action is Action.TAKEOFF:
            return landed
        if spec.is_move:  # as the agent checks: a move only once flying (not while a take-off still climbs)
            return flight_state is FlightState.FLYING
        return not landed

