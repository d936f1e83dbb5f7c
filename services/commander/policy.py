"""From slot decisions to flight commands: the map, latching of one-shot commands, and the rate cap."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from services.commander.mapping import CommandSpec, GestureMap
from services.commander.range_guard import RangeGuard
from services.commander.voting import Decision
from shared.messages import Action, FlightState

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
      the move to run out.
    - With a range guard, a move away from the operator is refused (and a running one stopped) once they are
      at the distance past which their gestures are no longer read reliably.
    - Stopping does not wait for the slot to close: once ``early_stop_frames`` frames in a row stop
      showing the moving gesture, :meth:`on_vote` asks for "hold" straight away. Starting a move needs
      a whole slot of evidence; stopping one is always safe, so it may be quick.
    """

    def __init__(self, gesture_map: GestureMap, slot_s: float = 1.0, move_overlap: float = 1.2,
                 early_stop_frames: int = 6, range_guard: RangeGuard | None = None) -> None:
        self.map = gesture_map
        self.range_guard = range_guard
        self.refusal: str | None = None  # why the last slot's command was refused (None: it was not)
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

    def on_slot(self, decision: Decision, flight_state: FlightState) -> Order | None:
        gesture = decision.gesture
        self.refusal = None
        let_go, self._let_go = self._let_go, None
        if gesture is not None and gesture == let_go:
            return None
        if gesture != self._latched:
            self._latched = None
        if gesture is None or self._latched is not None:
            return self._stop_if_moving(decision)
        spec = self.map.command_for(gesture, flight_state)
        if spec is None:
            return self._stop_if_moving(decision)
        if not self._applies(spec, flight_state):
            return None
        if self.range_guard is not None and self.range_guard.refuses(spec):
            self.refusal = (f"{spec.name} refused: the operator is about {self.range_guard.estimate_m:.1f} m away, "
                            f"at the reliable range limit ({self.range_guard.max_range_m:g} m)")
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
        return not landed


class RateLimiter:
    """At most ``max_per_s`` sends in any one-second window (the paper's 10 commands/s)."""

    def __init__(self, max_per_s: int = 10) -> None:
        if max_per_s < 1:
            raise ValueError("max_per_s must be >= 1")
        self.max_per_s = max_per_s
        self._sent: deque[int] = deque()

    def allow(self, now_ns: int) -> bool:
        while self._sent and now_ns - self._sent[0] >= 1_000_000_000:
            self._sent.popleft()
        if len(self._sent) >= self.max_per_s:
            return False
        self._sent.append(now_ns)
        return True
