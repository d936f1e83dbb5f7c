"""Bring the drone back to where its operator can be understood, when it hovers out of reach of their gestures.

Why: past about 7 m the operator's hand is too small to read (docs/numbers.md, "Long range"), and an unclear slot
makes the drone hold. A drone that drifted out there (wind, a sideways move along the limit) would then
hover out of reach of every command but the failsafes, until its battery ran down. The range guard keeps
the drone from being *sent* away past that range; this brings it back when it got there anyway.

The distance is the vehicle's own: the telemetry's position in the operator's frame (the operator at the origin),
which the drone agent reports whether or not a hand is seen. The vision workers' estimate from the hand's size
is what the guard uses, but out of range the hand is what is missing.

Pure logic, no clock: the caller passes the time of each slot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.commander.mapping import CommandSpec
from shared.messages import Action, FlightState

APPROACH = "approach"


@dataclass(frozen=True, slots=True)
class VehicleView:
    """What the recovery reads of the latest telemetry."""

    flight_state: FlightState
    position_m: tuple[float, float, float]  # operator's frame: the operator at the origin, +x away from them
    overridden: bool  # a safety override or an onboard failsafe is in charge

    @property
    def distance_m(self) -> float:
        return math.hypot(self.position_m[0], self.position_m[1])


class RangeRecovery:
    """Once the drone is at least ``beyond_m`` from the operator and no command has been understood for
    ``after_s``, it is flown straight towards the operator at ``speed_mps``, one slot's move at a time, until it is
    within ``to_m``; then it holds. A command understood on the way ends the approach at once, and the operator's
    command goes out as usual; so does a safety override, a failsafe or a landing.

    Each approach move lasts a little over a slot, like a held gesture's: if the commander stops, the drone stops.
    """

    def __init__(self, beyond_m: float, after_s: float, to_m: float, speed_mps: float) -> None:
        if not 0.0 < to_m < beyond_m:
            raise ValueError(f"need 0 < to_m < beyond_m, got to_m={to_m}, beyond_m={beyond_m}")
        if after_s < 0.0 or speed_mps <= 0.0:
            raise ValueError("after_s must be 0 or more and speed_mps positive")
        self.beyond_m = beyond_m
        self.after_s = after_s
        self.to_m = to_m
        self.speed_mps = speed_mps
        self.approaching = False
        self._understood_at: float | None = None  # the last slot with a command, or when waiting began

    def on_slot(self, now_s: float, commanded: bool, vehicle: VehicleView | None) -> CommandSpec | None:
        """One slot: ``commanded`` says whether it decided a command (a gesture that maps to one). Returns the
        approach move to send, "hold" when the approach has arrived, or None (nothing of the recovery's)."""
        if commanded or vehicle is None or vehicle.overridden or vehicle.flight_state is not FlightState.FLYING:
            self.approaching = False
            self._understood_at = now_s
            return None
        if self._understood_at is None:
            self._understood_at = now_s
        distance = vehicle.distance_m
        if self.approaching:
            if distance <= self.to_m:
                self.approaching = False
                self._understood_at = now_s
                return CommandSpec(name="hold", action=Action.HOVER)
            return self.towards_operator(vehicle)
        if distance >= self.beyond_m and now_s - self._understood_at >= self.after_s:
            self.approaching = True
            return self.towards_operator(vehicle)
        return None

    def towards_operator(self, vehicle: VehicleView) -> CommandSpec:
        """One approach move: straight at the operator, at the recovery's speed."""
        x, y, _ = vehicle.position_m
        d = vehicle.distance_m  # > to_m > 0 whenever an approach is flown
        return CommandSpec(name=APPROACH, action=Action.MOVE,
                           velocity_mps=(-self.speed_mps * x / d, -self.speed_mps * y / d, 0.0))
