"""The autopilot half of the MAVLink emulator: what an ArduCopter or a PX4 multicopter decides, flying the simulator.

Modes, arming checks, the command results and the setpoint rules, as the real ones apply them:

* arming is refused (ArduPilot: MAV_RESULT_FAILED with ``PreArm: …``; PX4: TEMPORARILY_REJECTED with
  ``Preflight Fail: …``) until the estimator is ready (``ready_after_s`` after start) and while the battery is at or
  below ``arm_battery_min_pct`` (PX4's BAT_LOW_THR is 15 %);
* ArduCopter flies velocity targets only in GUIDED and stops when none came for 3 s (its GUIDED velocity timeout);
* PX4 enters OFFBOARD only while its newest setpoint is younger than half a second (setpoints above 2 Hz), and
  when they stop for COM_OF_LOSS_T (1 s) it takes the offboard-loss action: Land, the default of COM_OBL_ACT (the
  action without an RC link, as a companion flies), or Hold;
* both disarm by themselves after landing (ArduCopter at touchdown in LAND/RTL, PX4 after COM_DISARM_LAND 2 s) and
  when armed on the ground without taking off (DISARM_DELAY / COM_DISARM_PRFLT, 10 s).

The simulator cannot be pulled out of its own return or landing phase, so a mode change away from RTL or LAND in
the air is refused here (a real autopilot would obey it). The take-off altitude is the simulator's own.
Thread-safe: the receiver calls the handlers, the telemetry loop ``tick`` and the getters.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.mavlink.modes import Autopilot, decode_set_mode
from services.drone_agent.mavlink.sequences import (
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_LANDING,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_LANDED_STATE_TAKEOFF,
    MAV_RESULT_ACCEPTED,
    MAV_RESULT_DENIED,
    MAV_RESULT_FAILED,
    MAV_RESULT_TEMPORARILY_REJECTED,
    Frames,
    ned_to_body,
)
from services.drone_agent.sim.vehicle import SimVehicle
from services.drone_agent.vehicle import ActionResult, BodyVelocity, FlightState, VehicleState

MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6
FORCE_ARM_MAGIC = 21196
HOLD_MODES = {Autopilot.ARDUPILOT: {"STABILIZE", "ALT_HOLD", "LOITER", "POSHOLD", "BRAKE", "GUIDED"},
              Autopilot.PX4: {"POSCTL", "ALTCTL", "AUTO.LOITER", "OFFBOARD"}}
KNOWN_MODES = {Autopilot.ARDUPILOT: HOLD_MODES[Autopilot.ARDUPILOT] | {"RTL", "LAND"},
               Autopilot.PX4: HOLD_MODES[Autopilot.PX4] | {"AUTO.TAKEOFF", "AUTO.RTL", "AUTO.LAND"}}
GEODETIC_HOME = {Autopilot.ARDUPILOT: (-35.363261, 149.165230, 584.0),  # ArduPilot SITL's CMAC
                 Autopilot.PX4: (47.397742, 8.545594, 488.0)}  # PX4 SITL's default (Zurich)


class AutopilotConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    autopilot: Autopilot = Autopilot.PX4
    ready_after_s: float = Field(3.0, ge=0.0)
    arm_battery_min_pct: float = Field(15.0, ge=0.0, le=100.0)
    guided_timeout_s: float = Field(3.0, gt=0.0)
    offboard_loss_s: float = Field(1.0, gt=0.0)
    offboard_min_rate_hz: float = Field(2.0, gt=0.0)
    offboard_loss_action: Literal["land", "hold"] = "land"
    disarm_idle_s: float = Field(10.0, gt=0.0)
    # World yaw of the emulated north: 90° puts north on the operator's left, so the drone facing the operator
    # heads west (270°), a heading that catches a swapped axis.
    north_yaw_deg: float = 90.0

    @property
    def disarm_after_landing_s(self) -> float:
        return 0.0 if self.autopilot is Autopilot.ARDUPILOT else 2.0


class EmulatedAutopilot:
    """The state an autopilot keeps beside the physics: armed, mode, the last velocity target, its own timers."""

    def __init__(self, vehicle: SimVehicle, config: AutopilotConfig, clock=time.monotonic) -> None:
        self.vehicle = vehicle
        self.config = config
        self.autopilot = config.autopilot
        self._clock = clock
        self._lock = threading.RLock()
        self.started_s = clock()
        home = vehicle.state().home_m
        self.frames = Frames(home, math.radians(config.north_yaw_deg))
        self.armed = False
        self.mode = "STABILIZE" if self.autopilot is Autopilot.ARDUPILOT else "POSCTL"
        self._armed_s = 0.0
        self._was_airborne = False
        self._landed_s: float | None = None
        self._setpoint_s: float | None = None
        self._setpoint_times: deque[float] = deque(maxlen=20)
        self.texts: deque[tuple[int, str]] = deque(maxlen=50)  # STATUSTEXTs not sent yet

    # ------------------------------------------------------------------ what the ground says
    @property
    def ready(self) -> bool:
        return self._clock() - self.started_s >= self.config.ready_after_s

    def state(self) -> VehicleState:
        return self.vehicle.state()

    def heading(self, state: VehicleState) -> float:
        return self.frames.heading(state.yaw_rad)

    def landed_state(self, state: VehicleState) -> int:
        return {FlightState.LANDED: MAV_LANDED_STATE_ON_GROUND, FlightState.TAKING_OFF: MAV_LANDED_STATE_TAKEOFF,
                FlightState.LANDING: MAV_LANDED_STATE_LANDING}.get(state.flight_state, MAV_LANDED_STATE_IN_AIR)

    def say(self, severity: int, text: str) -> None:
        self.texts.append((severity, text))

    def _refuse(self, text: str) -> int:
        if self.autopilot is Autopilot.ARDUPILOT:
            self.say(MAV_SEVERITY_CRITICAL, text)
            return MAV_RESULT_FAILED
        self.say(MAV_SEVERITY_CRITICAL, text)
        return MAV_RESULT_TEMPORARILY_REJECTED

    # ------------------------------------------------------------------ commands
    def arm(self, arm: bool, force: bool = False) -> int:
        with self._lock:
            state = self.state()
            if not arm:
                if state.flight_state is not FlightState.LANDED and not force:
                    return self._refuse("Disarm: vehicle in air" if self.autopilot is Autopilot.ARDUPILOT
                                        else "Disarming denied: not landed")
                self._disarm("commanded")
                return MAV_RESULT_ACCEPTED
            if self.armed:
                return MAV_RESULT_ACCEPTED
            if not force:
                problem = self._prearm_problem(state)
                if problem:
                    return self._refuse(problem)
            self.armed, self._armed_s, self._landed_s = True, self._clock(), None
            self.say(MAV_SEVERITY_INFO, "Arming motors" if self.autopilot is Autopilot.ARDUPILOT else "Armed")
            return MAV_RESULT_ACCEPTED

    def _prearm_problem(self, state: VehicleState) -> str:
        ardupilot = self.autopilot is Autopilot.ARDUPILOT
        if not self.ready:
            return "PreArm: EKF3 waiting for GPS config data" if ardupilot else "Preflight Fail: ekf2 not ready"
        if state.battery_pct <= self.config.arm_battery_min_pct:
            return ("PreArm: Battery 1 below minimum arming capacity" if ardupilot
                    else "Preflight Fail: low battery")
        if ardupilot and self.mode in ("RTL", "LAND"):
            return "Arm: Mode not armable"
        return ""

    def takeoff(self) -> int:
        with self._lock:
            state = self.state()
            if not self.armed:
                return self._refuse("Arm first" if self.autopilot is Autopilot.ARDUPILOT
                                    else "Takeoff denied: disarmed")
            if self.autopilot is Autopilot.ARDUPILOT and self.mode != "GUIDED":
                return self._refuse("Takeoff: not in GUIDED")
            if state.flight_state is not FlightState.LANDED:
                return MAV_RESULT_FAILED
            result = self.vehicle.takeoff()
            if result is ActionResult.DENIED_BATTERY:
                return self._refuse("Takeoff: battery low")
            if not result.accepted:
                return MAV_RESULT_FAILED
            if self.autopilot is Autopilot.PX4:
                self.mode = "AUTO.TAKEOFF"
            return MAV_RESULT_ACCEPTED

    def set_mode(self, custom_mode: float, custom_sub_mode: float) -> int:
        return self.change_mode(decode_set_mode(self.autopilot, custom_mode, custom_sub_mode))

    def change_mode(self, mode: str) -> int:
        with self._lock:
            if mode == self.mode:
                return MAV_RESULT_ACCEPTED
            if mode not in KNOWN_MODES[self.autopilot]:
                return self._refuse(f"Mode change to {mode} failed: not supported here")
            state = self.state()
            if mode == "OFFBOARD" and not self._offboard_stream_ok():
                return self._refuse("Switching to Offboard is currently not available")
            airborne = state.flight_state is not FlightState.LANDED
            if airborne and state.flight_state in (FlightState.RETURNING, FlightState.LANDING) \
                    and mode in HOLD_MODES[self.autopilot]:
                return self._refuse(f"Mode change to {mode} failed: emulator cannot leave {self.mode} in flight")
            if airborne and mode in ("RTL", "AUTO.RTL"):
                self.vehicle.return_home()
            elif airborne and mode in ("LAND", "AUTO.LAND"):
                self.vehicle.land()
            elif airborne and mode in HOLD_MODES[self.autopilot]:
                self.vehicle.hover()
            self.mode = mode
            self._setpoint_s = self._clock() if mode in ("GUIDED", "OFFBOARD") else None
            return MAV_RESULT_ACCEPTED

    def land(self) -> int:
        return self.change_mode("LAND" if self.autopilot is Autopilot.ARDUPILOT else "AUTO.LAND")

    def return_to_launch(self) -> int:
        return self.change_mode("RTL" if self.autopilot is Autopilot.ARDUPILOT else "AUTO.RTL")

    def refuse_denied(self, text: str) -> int:
        self.say(MAV_SEVERITY_WARNING, text)
        return MAV_RESULT_DENIED

    # ------------------------------------------------------------------ setpoints
    def velocity_target(self, north: float, east: float, down: float, yaw_rate_ned: float) -> None:
        """A velocity target in LOCAL_NED (the receiver rotates body-frame ones); obeyed in GUIDED / OFFBOARD."""
        with self._lock:
            now = self._clock()
            self._setpoint_times.append(now)
            if self.mode not in ("GUIDED", "OFFBOARD"):
                return
            self._setpoint_s = now
            state = self.state()
            forward, left, up = ned_to_body(north, east, down, self.heading(state))
            self.vehicle.set_body_velocity(BodyVelocity(forward=forward, left=left, up=up, yaw_rate=-yaw_rate_ned))

    def _offboard_stream_ok(self) -> bool:
        """PX4 offers OFFBOARD while its newest setpoint is fresh: younger than one period of the 2 Hz the rule asks
        for (one setpoint just before the switch will do, as MAVSDK's offboard start relies on)."""
        if not self._setpoint_times:
            return False
        return self._clock() - self._setpoint_times[-1] <= 1.0 / self.config.offboard_min_rate_hz

    # ------------------------------------------------------------------ the autopilot's own clock
    def tick(self) -> None:
        with self._lock:
            now = self._clock()
            state = self.state()
            self._setpoint_timeouts(now, state)
            if self.mode == "AUTO.TAKEOFF" and state.flight_state is FlightState.FLYING:
                self.mode = "AUTO.LOITER"  # PX4 holds where the take-off ended
            self._auto_disarm(now, state)

    def _setpoint_timeouts(self, now: float, state: VehicleState) -> None:
        if self._setpoint_s is None or state.flight_state is not FlightState.FLYING:
            return
        quiet = now - self._setpoint_s
        if self.mode == "GUIDED" and quiet > self.config.guided_timeout_s:
            self.vehicle.hover()  # ArduCopter stops and stays in GUIDED
            self._setpoint_s = None
        elif self.mode == "OFFBOARD" and quiet > self.config.offboard_loss_s:
            self.say(MAV_SEVERITY_CRITICAL, "Failsafe activated: no offboard")
            if self.config.offboard_loss_action == "land":
                self.mode = "AUTO.LAND"
                self.vehicle.land()
            else:
                self.mode = "AUTO.LOITER"
                self.vehicle.hover()
            self._setpoint_s = None

    def _auto_disarm(self, now: float, state: VehicleState) -> None:
        if not self.armed:
            return
        if state.flight_state is not FlightState.LANDED:
            self._was_airborne, self._landed_s = True, None
            return
        if self._was_airborne:
            self._landed_s = now if self._landed_s is None else self._landed_s
            if now - self._landed_s >= self.config.disarm_after_landing_s:
                self._disarm("landed")
        elif now - self._armed_s >= self.config.disarm_idle_s:
            self._disarm("armed on the ground without taking off")

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.say(MAV_SEVERITY_INFO, f"Disarming motors ({why})" if self.autopilot is Autopilot.ARDUPILOT
                     else f"Disarmed ({why})")
        self.armed, self._was_airborne, self._landed_s, self._setpoint_s = False, False, None, None
