"""The drone agent's decision point: commands, the safety monitor's verdict and onboard failsafes.

Priority, highest first:
1. onboard failsafes: battery at or below the landing threshold -> land; link to the edge lost -> return home;
2. the safety monitor's verdict (hover / land / return home) when it is not nominal;
3. commands from the commander, each checked for age, rate, state and the geofence.
Everything here is pure: time comes in as arguments, the vehicle is the small Vehicle interface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.vehicle import Vehicle, VehicleState, world_to_body
from shared.messages import Action, ActionResult, Command, FlightState
from shared.safety import Fault, RateLimiter, SafetyLevel


class Geofence(BaseModel):
    """A cylinder around home: horizontal radius plus altitude limits."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    radius_m: float = Field(20.0, gt=0)
    max_altitude_m: float = Field(10.0, gt=0)
    min_altitude_m: float = Field(0.3, ge=0)

    def violation(self, point: tuple[float, float, float], home: tuple[float, float, float]) -> str | None:
        horizontal = math.hypot(point[0] - home[0], point[1] - home[1])
        if horizontal > self.radius_m:
            return f"{horizontal:.1f} m from home (fence {self.radius_m:.0f} m)"
        if point[2] > self.max_altitude_m:
            return f"altitude {point[2]:.1f} m (ceiling {self.max_altitude_m:.0f} m)"
        if point[2] < self.min_altitude_m:
            return f"altitude {point[2]:.2f} m (floor {self.min_altitude_m:.2f} m)"
        return None


class ExecutorSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    geofence: Geofence = Field(default_factory=Geofence)
    land_battery_pct: float = Field(15.0, ge=0, le=100)
    link_loss_s: float = Field(3.0, gt=0, description="no word from the safety monitor: return home")
    max_commands_per_s: int = Field(10, ge=1)
    require_safety_monitor: bool = True


@dataclass(frozen=True)
class Verdict:
    result: ActionResult
    reason: str = ""
    fault: Fault | None = None

    @property
    def accepted(self) -> bool:
        return self.result.accepted


ACCEPTED = Verdict(ActionResult.ACCEPTED)


def operator_to_body(v: tuple[float, float, float], yaw_rad: float) -> tuple[float, float, float]:
    """An operator-frame (= world-frame) velocity as a body-frame setpoint for a drone heading ``yaw_rad``.

    Facing the operator (yaw = pi on the centre line) the operator's forward is the body's back and their
    left the body's right; off the centre line the drone's real heading is used, so "left" stays the
    operator's left instead of curving around them.
    """
    forward, left = world_to_body(v[0], v[1], yaw_rad)
    return (forward, left, v[2])


class CommandExecutor:
    def __init__(self, vehicle: Vehicle, settings: ExecutorSettings | None = None) -> None:
        self.vehicle = vehicle
        self.settings = settings or ExecutorSettings()
        self.safety_level = SafetyLevel.NOMINAL
        self.safety_reason = ""
        self.failsafe: Fault | None = None
        self.failsafe_reason = ""
        self.safety_fault: Fault | None = None
        self.active_action = "idle"
        self._move_until_ns: int | None = None
        self._last_safety_ns: int | None = None
        # When this executor first ran: a drone already in the air when its agent (re)starts gets link_loss_s from
        # then for a first verdict, instead of being sent home before the safety monitor could be heard at all.
        self._started_ns: int | None = None
        self._rate = RateLimiter(self.settings.max_commands_per_s)

    # -- inputs -------------------------------------------------------------------------------------

    def on_safety(self, level: SafetyLevel, reason: str, now_ns: int, fault: Fault | None = None) -> None:
        self._last_safety_ns = now_ns
        if level is self.safety_level:
            return
        self.safety_level, self.safety_reason, self.safety_fault = level, reason, fault
        if self.failsafe is None and level is not SafetyLevel.NOMINAL:
            self._apply_safety(level)

    def on_command(self, command: Command, now_ns: int) -> Verdict:
        verdict = self._check(command, now_ns)
        if verdict.accepted:
            self._execute(command, now_ns)
        return verdict

    def tick(self, now_ns: int) -> None:
        """Call often (10–50 Hz): ends moves, and raises onboard failsafes."""
        if self._started_ns is None:
            self._started_ns = now_ns
        state = self.vehicle.state()
        airborne = state.flight_state is not FlightState.LANDED
        if self._move_until_ns is not None and now_ns >= self._move_until_ns:
            self._move_until_ns = None
            self.vehicle.hover()
            self.active_action = "hover"
        if not airborne:
            # On the ground a failsafe ends once its cause has: a low battery never does.
            if self.failsafe and state.battery_pct > self.settings.land_battery_pct and not self._link_lost(now_ns):
                self.failsafe, self.failsafe_reason = None, ""
            self.active_action = "landed" if self._move_until_ns is None else self.active_action
            return
        if self.failsafe is None and state.battery_pct <= self.settings.land_battery_pct:
            self._raise_failsafe(Fault.BATTERY_LOW,
                                 f"battery {state.battery_pct:.0f}% <= {self.settings.land_battery_pct:.0f}%",
                                 Action.LAND)
        elif self.failsafe is None and self._link_lost(now_ns):
            self._raise_failsafe(Fault.LINK_LOST, "link to the edge lost", Action.RETURN_HOME)
        elif self.failsafe is None and self._move_until_ns is not None:
            breach = self.settings.geofence.violation(state.position_m, state.home_m)
            if breach and "floor" not in breach:
                self._move_until_ns = None
                self.vehicle.hover()
                self.active_action = f"hover (geofence: {breach})"

    # -- internals ----------------------------------------------------------------------------------

    def _link_lost(self, now_ns: int) -> bool:
        if not self.settings.require_safety_monitor:
            return False
        last = self._last_safety_ns if self._last_safety_ns is not None else self._started_ns
        return last is None or (now_ns - last) / 1e9 > self.settings.link_loss_s

    def _may_take_off(self, now_ns: int) -> bool:
        """Take-off needs a safety monitor heard, and lately: the grace an agent started in flight gets is not one."""
        if not self.settings.require_safety_monitor:
            return True
        return self._last_safety_ns is not None and not self._link_lost(now_ns)

    def _check(self, command: Command, now_ns: int) -> Verdict:
        age_ms = (now_ns - command.publish_ns) / 1e6
        if age_ms > command.ttl_ms:
            return Verdict(ActionResult.EXPIRED, f"expired: {age_ms:.0f} ms old, ttl {command.ttl_ms} ms",
                           Fault.STALE_COMMAND)
        if not self._rate.allow(now_ns):
            return Verdict(ActionResult.RATE_LIMITED, f"over {self.settings.max_commands_per_s} commands/s",
                           Fault.COMMAND_FLOOD)
        if self.failsafe is not None:
            return Verdict(ActionResult.DENIED_FAILSAFE, f"failsafe active: {self.failsafe_reason}", self.failsafe)
        if self.safety_level is not SafetyLevel.NOMINAL:
            return Verdict(ActionResult.DENIED_SAFETY,
                           f"safety override: {self.safety_level.value} ({self.safety_reason})", self.safety_fault)
        state = self.vehicle.state()
        landed = state.flight_state is FlightState.LANDED
        match command.action:
            case Action.TAKEOFF:
                if not landed:
                    return Verdict(ActionResult.DENIED_NOT_LANDED, "already airborne")
                if not self._may_take_off(now_ns):
                    return Verdict(ActionResult.DENIED_NO_SAFETY_MONITOR, "no safety monitor heard: take-off refused",
                                   Fault.NO_SAFETY_MONITOR)
                if state.battery_pct <= self.settings.land_battery_pct + 5:
                    return Verdict(ActionResult.DENIED_BATTERY,
                                   f"battery {state.battery_pct:.0f}% too low to take off", Fault.BATTERY_LOW)
            case Action.MOVE:
                if state.flight_state is not FlightState.FLYING:
                    return Verdict(ActionResult.DENIED_STATE, f"cannot move while {state.flight_state.value}")
                breach = self._fence_breach(state, command)
                if breach:
                    return Verdict(ActionResult.DENIED_GEOFENCE, f"would leave the geofence: {breach}",
                                   Fault.GEOFENCE)
            case Action.HOVER | Action.LAND | Action.RETURN_HOME:
                if landed:
                    return Verdict(ActionResult.DENIED_LANDED, "landed")
        return ACCEPTED

    def _fence_breach(self, state: VehicleState, command: Command) -> str | None:
        end = tuple(p + v * command.duration_s for p, v in zip(state.position_m, command.velocity_mps, strict=True))
        return self.settings.geofence.violation(end, state.home_m)  # type: ignore[arg-type]

    def _execute(self, command: Command, now_ns: int) -> None:
        self._move_until_ns = None
        match command.action:
            case Action.TAKEOFF:
                self.vehicle.takeoff()
            case Action.LAND:
                self.vehicle.land()
            case Action.HOVER:
                self.vehicle.hover()
            case Action.RETURN_HOME:
                self.vehicle.return_home()
            case Action.MOVE:
                yaw = self.vehicle.state().yaw_rad
                self.vehicle.set_body_velocity(*operator_to_body(command.velocity_mps, yaw))
                self._move_until_ns = now_ns + int(command.duration_s * 1e9)
        self.active_action = command.name

    def _apply_safety(self, level: SafetyLevel) -> None:
        if self.vehicle.state().flight_state is FlightState.LANDED:
            return
        self._move_until_ns = None
        if level is SafetyLevel.HOVER:
            self.vehicle.hover()
        elif level is SafetyLevel.LAND:
            self.vehicle.land()
        elif level is SafetyLevel.RETURN_HOME:
            self.vehicle.return_home()
        self.active_action = f"safety {level.value}"

    def _raise_failsafe(self, fault: Fault, reason: str, action: Action) -> None:
        self.failsafe, self.failsafe_reason = fault, reason
        self._move_until_ns = None
        (self.vehicle.land if action is Action.LAND else self.vehicle.return_home)()
        self.active_action = f"failsafe {action.value}"
