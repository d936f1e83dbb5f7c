"""What the backend sends for each action and how it reads the answers: pure, so each rule is tested on its own.

* the command sequences (take-off is: the take-off mode, arm, MAV_CMD_NAV_TAKEOFF; a move in ArduCopter is GUIDED,
  in PX4 OFFBOARD);
* COMMAND_ACK results as :class:`~shared.messages.ActionResult` (a refusal while the battery is low, or that the
  autopilot's STATUSTEXT blames on the battery, is DENIED_BATTERY; no answer in time is TIMEOUT);
* the vehicle's flight state from its armed flag, EXTENDED_SYS_STATE's landed state and its mode;
* the frames: LOCAL_POSITION_NED (north, east, down from the EKF origin) to the world frame of
  :mod:`services.drone_agent.vehicle` (x away from the operator, y their left, z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.drone_agent.mavlink.modes import (
    CONTROL_MODE,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    TAKEOFF_MODE,
    Autopilot,
    encode_mode,
)
from shared.messages import Action, ActionResult, FlightState

# MAVLink numbers used here (common.xml), kept local so this module needs no pymavlink.
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_CANCELLED = 6
MAV_LANDED_STATE_UNDEFINED = 0
MAV_LANDED_STATE_ON_GROUND = 1
MAV_LANDED_STATE_IN_AIR = 2
MAV_LANDED_STATE_TAKEOFF = 3
MAV_LANDED_STATE_LANDING = 4

RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                5: "IN_PROGRESS", 6: "CANCELLED"}


@dataclass(frozen=True)
class Step:
    """One COMMAND_LONG and what it is for (said in logs and in a refusal's reason)."""

    what: str
    command: int
    params: tuple[float, float, float, float, float, float, float]


def set_mode_step(autopilot: Autopilot, mode: str) -> Step:
    custom, sub = encode_mode(autopilot, mode)
    return Step(f"mode {mode}", MAV_CMD_DO_SET_MODE,
                (float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(custom), float(sub), 0.0, 0.0, 0.0, 0.0))


def arm_step(arm: bool = True) -> Step:
    return Step("arm" if arm else "disarm", MAV_CMD_COMPONENT_ARM_DISARM,
                (1.0 if arm else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))


# A disarm with param2 21196 is forced: both autopilots then stop the motors even in the air.
EMERGENCY_STOP = Step("emergency stop", MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0, 0.0, 0.0, 0.0, 0.0, 0.0))


def takeoff_steps(autopilot: Autopilot, mode: str, armed: bool, altitude_m: float) -> list[Step]:
    """ArduCopter: GUIDED, arm, NAV_TAKEOFF to ``altitude_m`` above home (param7). PX4: arm, then NAV_TAKEOFF, which
    switches to AUTO.TAKEOFF itself (param7 is AMSL there; NaN keeps MIS_TAKEOFF_ALT, as MAVSDK sends it)."""
    steps = []
    if autopilot is Autopilot.ARDUPILOT and mode != TAKEOFF_MODE[autopilot]:
        steps.append(set_mode_step(autopilot, TAKEOFF_MODE[autopilot]))
    if not armed:
        steps.append(arm_step())
    altitude = altitude_m if autopilot is Autopilot.ARDUPILOT else math.nan
    steps.append(Step("takeoff", MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, altitude)))
    return steps


def mode_steps(autopilot: Autopilot, mode: str, target: str) -> list[Step]:
    """Nothing when the vehicle is already in ``target``."""
    return [] if mode == target else [set_mode_step(autopilot, target)]


def ack_result(result: int | None, *, battery_low: bool = False, statustext: str = "") -> ActionResult:
    """A COMMAND_ACK's result (None: no answer in time) as the agent's ActionResult."""
    if result is None:
        return ActionResult.TIMEOUT
    if result in (MAV_RESULT_ACCEPTED, MAV_RESULT_IN_PROGRESS):
        return ActionResult.ACCEPTED
    if result == MAV_RESULT_UNSUPPORTED:
        return ActionResult.UNSUPPORTED
    if battery_low or "batt" in statustext.lower():
        return ActionResult.DENIED_BATTERY
    if result in (MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_DENIED):
        return ActionResult.DENIED_STATE
    return ActionResult.FAILED


def refusal_reason(step: Step, result: int | None, statustext: str = "") -> str:
    said = f" ({statustext})" if statustext else ""
    if result is None:
        return f"{step.what}: no COMMAND_ACK in time{said}"
    return f"{step.what}: {RESULT_NAMES.get(result, str(result))}{said}"


def flight_state(autopilot: Autopilot, armed: bool, landed_state: int, mode: str) -> FlightState:
    """The agent's flight state from what the autopilot says. EXTENDED_SYS_STATE's landed state comes first where
    it is known; the mode tells returning from flying (and landing or taking off where the landed state is
    UNDEFINED, as some ArduPilot builds send it)."""
    if not armed:
        return FlightState.LANDED
    if landed_state == MAV_LANDED_STATE_ON_GROUND:
        return FlightState.TAKING_OFF if mode in ("AUTO.TAKEOFF",) else FlightState.LANDED
    if landed_state == MAV_LANDED_STATE_TAKEOFF or mode == "AUTO.TAKEOFF":
        return FlightState.TAKING_OFF
    if landed_state == MAV_LANDED_STATE_LANDING or mode in ("LAND", "AUTO.LAND"):
        return FlightState.LANDING
    if mode in ("RTL", "AUTO.RTL", "SMART_RTL"):
        return FlightState.RETURNING
    return FlightState.FLYING


def control_mode(autopilot: Autopilot) -> str:
    return CONTROL_MODE[autopilot]


def action_of(step_what: str) -> Action:
    return Action.TAKEOFF if step_what in ("arm", "takeoff") else Action.MOVE


@dataclass(frozen=True)
class Frames:
    """LOCAL_NED ↔ world. ``home_m`` is the world position of the LOCAL_POSITION_NED origin, ``north_yaw`` the world
    yaw (counter-clockwise from world +x) of north. A NED heading ψ (clockwise from north) is world yaw
    ``north_yaw - ψ``; east is north turned a quarter clockwise."""

    home_m: tuple[float, float, float]
    north_yaw: float

    @staticmethod
    def facing_operator(home_m: tuple[float, float, float], heading: float) -> Frames:
        """The frames when the vehicle stands at home facing the operator (world yaw π) with NED heading ψ."""
        return Frames(home_m, _wrap(math.pi + heading))

    def ned_to_world_vector(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        c, s = math.cos(self.north_yaw), math.sin(self.north_yaw)
        return north * c + east * s, north * s - east * c, -down

    def world_to_ned_vector(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        c, s = math.cos(self.north_yaw), math.sin(self.north_yaw)
        return x * c + y * s, x * s - y * c, -z

    def ned_to_world(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        dx, dy, dz = self.ned_to_world_vector(north, east, down)
        return self.home_m[0] + dx, self.home_m[1] + dy, self.home_m[2] + dz

    def world_to_ned(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        return self.world_to_ned_vector(x - self.home_m[0], y - self.home_m[1], z - self.home_m[2])

    def world_yaw(self, heading: float) -> float:
        return _wrap(self.north_yaw - heading)

    def heading(self, world_yaw: float) -> float:
        return _wrap(self.north_yaw - world_yaw)


def body_to_ned(forward: float, left: float, up: float, heading: float) -> tuple[float, float, float]:
    """A body-frame velocity (forward, left, up) as LOCAL_NED north, east, down for a vehicle heading ``heading``."""
    c, s = math.cos(heading), math.sin(heading)
    return forward * c + left * s, forward * s - left * c, -up


def ned_to_body(north: float, east: float, down: float, heading: float) -> tuple[float, float, float]:
    c, s = math.cos(heading), math.sin(heading)
    return north * c + east * s, north * s - east * c, -down


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
