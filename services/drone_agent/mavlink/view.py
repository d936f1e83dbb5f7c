"""What the backend knows of its vehicle, kept from the messages it receives: pure (any object with
``get_type()`` and the message's fields will do), so tests feed it messages without a link.

HEARTBEAT gives the autopilot, its mode and the armed flag; EXTENDED_SYS_STATE the landed state; LOCAL_POSITION_NED
the position and velocity (GLOBAL_POSITION_INT stands in, relative to HOME_POSITION or the first fix, where a
vehicle sends no local position); ATTITUDE the heading; BATTERY_STATUS, else SYS_STATUS, the battery.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from services.drone_agent.mavlink.modes import Autopilot, autopilot_of, decode_mode
from services.drone_agent.mavlink.sequences import (
    MAV_LANDED_STATE_IN_AIR,
    MAV_LANDED_STATE_ON_GROUND,
    MAV_LANDED_STATE_UNDEFINED,
    Frames,
    flight_state,
)
from services.drone_agent.vehicle import FlightState, VehicleState

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
EARTH_RADIUS_M = 6378137.0
ON_GROUND_BELOW_M = 0.15  # without a landed state: armed this low is still on the ground


def _finite(what: str, *values: float) -> tuple[float, ...]:
    """``values`` if all are finite; a NaN position would pass every geofence check (each comparison is false), so
    a reading with one is refused whole (MavlinkLink logs it once) and the last good one stands."""
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite {what} {values}")
    return values


@dataclass
class VehicleView:
    """The newest of each reading; ``autopilot`` set from the configuration or the first autopilot heartbeat."""

    autopilot: Autopilot | None = None
    system: int | None = None
    component: int | None = None
    heartbeat_s: float | None = None
    armed: bool = False
    mode: str = ""
    landed_state: int = MAV_LANDED_STATE_UNDEFINED
    ned: tuple[float, float, float] | None = None
    ned_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heading: float | None = None
    battery_pct: float | None = None
    position_s: float | None = None  # when the latest position came (the link's monotonic clock)
    statustexts: list[tuple[float, str]] = field(default_factory=list)
    _global_origin: tuple[float, float, float] | None = None
    _local_seen: bool = False

    def update(self, msg: Any, now_s: float) -> bool:
        """Takes one message; True when it was the vehicle's (a heartbeat from another component is not)."""
        kind = msg.get_type()
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is None:
            return False
        if kind == "HEARTBEAT":
            return bool(handler(msg, now_s))
        if self.system is not None and msg.get_srcSystem() != self.system:
            return False
        handler(msg, now_s)
        return True

    def _on_heartbeat(self, msg: Any, now_s: float) -> bool:
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type == MAV_TYPE_GCS:
            return False  # a ground station, a camera, another companion
        if self.system is None:
            self.system, self.component = msg.get_srcSystem(), msg.get_srcComponent()
        elif (msg.get_srcSystem(), msg.get_srcComponent()) != (self.system, self.component):
            return False
        if self.autopilot is None:
            self.autopilot = autopilot_of(msg.autopilot) or Autopilot.ARDUPILOT
        self.heartbeat_s = now_s
        self.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.mode = decode_mode(self.autopilot, msg.custom_mode)
        return True

    def _on_extended_sys_state(self, msg: Any, now_s: float) -> None:
        self.landed_state = int(msg.landed_state)

    def _on_local_position_ned(self, msg: Any, now_s: float) -> None:
        x, y, z = _finite("position", float(msg.x), float(msg.y), float(msg.z))
        vx, vy, vz = _finite("velocity", float(msg.vx), float(msg.vy), float(msg.vz))
        self._local_seen = True
        self.ned, self.ned_velocity, self.position_s = (x, y, z), (vx, vy, vz), now_s

    def _on_home_position(self, msg: Any, now_s: float) -> None:
        self._global_origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)

    def _on_global_position_int(self, msg: Any, now_s: float) -> None:
        if self._local_seen:
            return
        lat, lon = msg.lat / 1e7, msg.lon / 1e7
        if self._global_origin is None:
            self._global_origin = (lat, lon, (msg.alt - msg.relative_alt) / 1000.0)
        lat0, lon0, _ = self._global_origin
        north = math.radians(lat - lat0) * EARTH_RADIUS_M
        east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        self.ned = (north, east, -msg.relative_alt / 1000.0)
        self.ned_velocity = (msg.vx / 100.0, msg.vy / 100.0, msg.vz / 100.0)
        self.position_s = now_s

    def _on_attitude(self, msg: Any, now_s: float) -> None:
        self.heading = _finite("yaw", float(msg.yaw))[0]

    def _on_battery_status(self, msg: Any, now_s: float) -> None:
        if msg.battery_remaining >= 0:
            self.battery_pct = float(min(100, msg.battery_remaining))

    def _on_sys_status(self, msg: Any, now_s: float) -> None:
        if msg.battery_remaining >= 0 and self.battery_pct is None:
            self.battery_pct = float(min(100, msg.battery_remaining))

    def _on_statustext(self, msg: Any, now_s: float) -> None:
        text = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode(errors="replace")
        self.statustexts = [*self.statustexts[-19:], (now_s, text.rstrip("\x00"))]

    # ------------------------------------------------------------------ what it amounts to
    def texts_since(self, since_s: float) -> str:
        return "; ".join(text for at, text in self.statustexts if at >= since_s)

    def effective_landed_state(self) -> int:
        if self.landed_state != MAV_LANDED_STATE_UNDEFINED or self.ned is None:
            return self.landed_state
        return MAV_LANDED_STATE_ON_GROUND if -self.ned[2] < ON_GROUND_BELOW_M else MAV_LANDED_STATE_IN_AIR

    def flight_state(self) -> FlightState:
        if self.autopilot is None:
            return FlightState.LANDED
        return flight_state(self.autopilot, self.armed, self.effective_landed_state(), self.mode)

    def vehicle_state(self, frames: Frames, now_s: float) -> VehicleState:
        ned = self.ned or (0.0, 0.0, 0.0)
        heading = self.heading if self.heading is not None else frames.heading(math.pi)
        return VehicleState(flight_state=self.flight_state(), position_m=frames.ned_to_world(*ned),
                            velocity_mps=frames.ned_to_world_vector(*self.ned_velocity),
                            yaw_rad=frames.world_yaw(heading),
                            battery_pct=self.battery_pct if self.battery_pct is not None else 100.0,
                            home_m=frames.home_m, time_s=now_s,
                            state_age_s=max(0.0, now_s - self.position_s) if self.position_s is not None else 0.0)
