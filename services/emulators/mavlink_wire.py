"""The MAVLink messages of the emulated autopilot: its telemetry, and its answers to what a ground station or a
companion sends (commands, modes, setpoints, parameters, missions, FTP, time sync). No sockets: a link hands
messages in and gets the replies back, so every answer is tested without a network.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from services.drone_agent.mavlink.modes import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    Autopilot,
    decode_mode,
    heartbeat_custom_mode,
)
from services.drone_agent.mavlink.sequences import MAV_RESULT_ACCEPTED, MAV_RESULT_UNSUPPORTED, body_to_ned
from services.drone_agent.vehicle import FlightState, VehicleState
from services.emulators.mavlink_autopilot import FORCE_ARM_MAGIC, GEODETIC_HOME, EmulatedAutopilot

log = logging.getLogger("skyhand.emulator.mavlink")

EARTH_RADIUS_M = 6378137.0
SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
           | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav.MAV_SYS_STATUS_SENSOR_GPS
           | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_SENSOR_BATTERY
           | mav.MAV_SYS_STATUS_PREARM_CHECK)
NOT_READY = mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_PREARM_CHECK
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
PARAMS = {Autopilot.PX4: {"MIS_TAKEOFF_ALT": 1.0, "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0,
                          "COM_DISARM_LAND": 2.0, "MPC_XY_VEL_MAX": 1.0, "SYS_AUTOSTART": 4001.0},
          Autopilot.ARDUPILOT: {"PILOT_TKOFF_ALT": 100.0, "RTL_ALT": 1500.0, "WPNAV_SPEED": 100.0,
                                "DISARM_DELAY": 10.0, "FRAME_CLASS": 1.0}}
VELOCITY_IGNORED = 0b111000
YAW_RATE_IGNORED = 0b100000000000
BODY_FRAMES = (mav.MAV_FRAME_BODY_NED, mav.MAV_FRAME_BODY_OFFSET_NED)
FTP_NAK, FTP_ERR_UNKNOWN_COMMAND = 129, 9
PROTOCOL_VERSION_ID = 300  # in the dialect as a message, without its id constant


class AutopilotWire:
    """Encodes the autopilot's messages and answers the ones it receives; one per emulator, shared by its links."""

    def __init__(self, autopilot: EmulatedAutopilot, position_lost: Callable[[], bool] = lambda: False) -> None:
        self.ap = autopilot
        self._position_lost = position_lost  # a scenario's injected telemetry loss: no attitude or position then
        self.kind = autopilot.autopilot
        self.params = dict(PARAMS[self.kind])
        self.lat0, self.lon0, self.alt0 = GEODETIC_HOME[self.kind]
        self.enc = mav.MAVLink(None, srcSystem=1, srcComponent=1)  # builds messages; each link numbers its own

    # ------------------------------------------------------------------ telemetry
    def telemetry(self, tick: int, rate_hz: int) -> list[Any]:
        """What goes out at ``tick`` of a loop at ``rate_hz``: positions each tick, status at 2 Hz, 1 Hz the rest."""
        ap, state = self.ap, self.ap.state()
        out: list[Any] = [] if self._position_lost() else [self.attitude(state), self.local_position(state),
                                                        self.global_position(state)]
        if tick % max(1, rate_hz // 2) == 0:
            out += [self.sys_status(state), self.enc.extended_sys_state_encode(0, ap.landed_state(state)),
                    self.gps_raw(state)]
        if tick % rate_hz == 0:
            out += [self.heartbeat(), self.battery_status(state), self.home_position()]
        while ap.texts:
            severity, text = ap.texts.popleft()
            out.append(self.enc.statustext_encode(severity, text.encode()[:50]))
        return out

    def heartbeat(self) -> Any:
        ap = self.ap
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if ap.mode in ("GUIDED", "OFFBOARD") or ap.mode.startswith("AUTO") or ap.mode in ("RTL", "LAND"):
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base |= MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if ap.armed else mav.MAV_STATE_STANDBY if ap.ready else mav.MAV_STATE_BOOT
        autopilot = MAV_AUTOPILOT_PX4 if self.kind is Autopilot.PX4 else MAV_AUTOPILOT_ARDUPILOTMEGA
        return self.enc.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, autopilot, base,
                                         heartbeat_custom_mode(self.kind, ap.mode), status)

    def sys_status(self, state: VehicleState) -> Any:
        health = SENSORS if self.ap.ready else SENSORS & ~NOT_READY
        if state.battery_pct <= self.ap.config.arm_battery_min_pct:
            health &= ~(mav.MAV_SYS_STATUS_SENSOR_BATTERY | mav.MAV_SYS_STATUS_PREARM_CHECK)
        if self.ap.armed:
            health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK  # PX4 clears it once armed: not armable again
        current = 1500 if state.flight_state is not FlightState.LANDED else 50
        return self.enc.sys_status_encode(SENSORS, SENSORS, health, 200, _millivolts(state), current,
                                          round(state.battery_pct), 0, 0, 0, 0, 0, 0)

    def battery_status(self, state: VehicleState) -> Any:
        cells = [_millivolts(state)] + [65535] * 9
        return self.enc.battery_status_encode(0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500,
                                              cells, -1, -1, -1, round(state.battery_pct))

    def attitude(self, state: VehicleState) -> Any:
        return self.enc.attitude_encode(self._boot_ms(), 0.0, 0.0, self.ap.heading(state), 0.0, 0.0, 0.0)

    def local_position(self, state: VehicleState) -> Any:
        north, east, down = self.ap.frames.world_to_ned(*state.position_m)
        vn, ve, vd = self.ap.frames.world_to_ned_vector(*state.velocity_mps)
        return self.enc.local_position_ned_encode(self._boot_ms(), north, east, down, vn, ve, vd)

    def geodetic(self, state: VehicleState) -> tuple[int, int, int, int]:
        """lat, lon (1e-7 degrees), AMSL and relative altitude (mm)."""
        north, east, down = self.ap.frames.world_to_ned(*state.position_m)
        lat = self.lat0 + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon0 + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat0))))
        return round(lat * 1e7), round(lon * 1e7), round((self.alt0 - down) * 1000), round(-down * 1000)

    def global_position(self, state: VehicleState) -> Any:
        lat, lon, alt, rel = self.geodetic(state)
        vn, ve, vd = self.ap.frames.world_to_ned_vector(*state.velocity_mps)
        hdg = round(math.degrees(self.ap.heading(state)) * 100) % 36000
        return self.enc.global_position_int_encode(self._boot_ms(), lat, lon, alt, rel, round(vn * 100),
                                                   round(ve * 100), round(vd * 100), hdg)

    def gps_raw(self, state: VehicleState) -> Any:
        lat, lon, alt, _ = self.geodetic(state)
        return self.enc.gps_raw_int_encode(int(time.time() * 1e6), mav.GPS_FIX_TYPE_3D_FIX, lat, lon, alt, 80, 120,
                                           0, 65535, 14)

    def home_position(self) -> Any:
        return self.enc.home_position_encode(round(self.lat0 * 1e7), round(self.lon0 * 1e7), round(self.alt0 * 1000),
                                             0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def autopilot_version(self) -> Any:
        version = (4 << 24) | (5 << 16) | (7 << 8) | 255 if self.kind is Autopilot.ARDUPILOT else \
            (1 << 24) | (15 << 16) | (0 << 8) | 255
        return self.enc.autopilot_version_encode(CAPABILITIES, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                 0, 0, 0x5359484E44)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self.ap.started_s) * 1000) & 0xFFFFFFFF

    # ------------------------------------------------------------------ what comes in
    def answer(self, msg: Any) -> list[Any]:
        """The replies to one received message (empty for one the autopilot just takes, or ignores)."""
        kind = msg.get_type()
        target = getattr(msg, "target_system", 1)
        if target not in (0, 1):
            return []
        match kind:
            case "COMMAND_LONG" | "COMMAND_INT":
                return self.command(msg)
            case "SET_MODE":
                custom = int(msg.custom_mode)
                main, sub = (custom, 0) if self.kind is Autopilot.ARDUPILOT else (custom >> 16 & 0xFF,
                                                                                 custom >> 24 & 0xFF)
                return [self.enc.command_ack_encode(mav.MAV_CMD_DO_SET_MODE, self.ap.set_mode(main, sub))]
            case "SET_POSITION_TARGET_LOCAL_NED":
                self.setpoint(msg)
            case "PARAM_REQUEST_LIST":
                return [self._param(name) for name in self.params]
            case "PARAM_REQUEST_READ":
                return self.param_read(msg)
            case "PARAM_SET":
                name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id
                if name in self.params:
                    self.params[name] = float(msg.param_value)
                    return [self._param(name)]
            case "MISSION_REQUEST_LIST":
                return [self.enc.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                      msg.mission_type)]
            case "MISSION_COUNT":
                return [self.enc.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                    mav.MAV_MISSION_UNSUPPORTED, msg.mission_type)]
            case "PING" if msg.target_system == 0:
                # A ping request (target 0) is answered to its sender, as PX4 and ArduPilot do: MAVSDK times links so.
                return [self.enc.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())]
            case "TIMESYNC" if msg.tc1 == 0:
                return [self.enc.timesync_encode(time.monotonic_ns(), msg.ts1)]
            case "FILE_TRANSFER_PROTOCOL":
                return [self.ftp_nak(msg)]
        return []

    def command(self, msg: Any) -> list[Any]:
        ap, cmd = self.ap, msg.command
        p = [0.0 if math.isnan(x) else float(x) for x in (msg.param1, msg.param2, msg.param3, msg.param4)]  # NaN: unset
        extra: list[Any] = []
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            result = ap.arm(p[0] >= 0.5, force=round(p[1]) == FORCE_ARM_MAGIC)
        elif cmd == mav.MAV_CMD_NAV_TAKEOFF:
            result = ap.takeoff()
        elif cmd == mav.MAV_CMD_NAV_LAND:
            result = ap.land()
        elif cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = ap.return_to_launch()
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            result = ap.set_mode(p[1], p[2])
        elif cmd in (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_DO_CHANGE_SPEED):
            result = MAV_RESULT_ACCEPTED  # its streams keep their own rates
        elif cmd in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                     mav.MAV_CMD_GET_HOME_POSITION, mav.MAV_CMD_REQUEST_PROTOCOL_VERSION):
            extra = self.requested(cmd, int(p[0]))
            result = MAV_RESULT_ACCEPTED if extra else MAV_RESULT_UNSUPPORTED
        else:
            result = MAV_RESULT_UNSUPPORTED
        ack = self.enc.command_ack_encode(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        texts = self.telemetry_texts()
        return [ack, *extra, *texts]

    def requested(self, cmd: int, message_id: int) -> list[Any]:
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            message_id = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        elif cmd == mav.MAV_CMD_GET_HOME_POSITION:
            message_id = mav.MAVLINK_MSG_ID_HOME_POSITION
        elif cmd == mav.MAV_CMD_REQUEST_PROTOCOL_VERSION:
            message_id = PROTOCOL_VERSION_ID
        state = self.ap.state()
        builders = {
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.autopilot_version,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            PROTOCOL_VERSION_ID: lambda: self.enc.protocol_version_encode(200, 100, 200, [0] * 8,
                                                                                          [0] * 8),
            mav.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: lambda: self.sys_status(state),
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: lambda: self.battery_status(state),
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: lambda: self.enc.extended_sys_state_encode(
                0, self.ap.landed_state(state)),
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: lambda: self.gps_raw(state),
            mav.MAVLINK_MSG_ID_ATTITUDE: lambda: self.attitude(state),
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: lambda: self.global_position(state),
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lambda: self.local_position(state),
        }
        build = builders.get(message_id)
        return [build()] if build is not None else []

    def telemetry_texts(self) -> list[Any]:
        out = []
        while self.ap.texts:
            severity, text = self.ap.texts.popleft()
            out.append(self.enc.statustext_encode(severity, text.encode()[:50]))
        return out

    def setpoint(self, msg: Any) -> None:
        mask = int(msg.type_mask)
        vx, vy, vz = (0.0, 0.0, 0.0) if mask & VELOCITY_IGNORED == VELOCITY_IGNORED else (msg.vx, msg.vy, msg.vz)
        yaw_rate = 0.0 if mask & YAW_RATE_IGNORED else float(msg.yaw_rate)
        if msg.coordinate_frame in BODY_FRAMES:  # x forward, y right, z down
            vx, vy, vz = body_to_ned(vx, -vy, -vz, self.ap.heading(self.ap.state()))
        elif msg.coordinate_frame not in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_OFFSET_NED):
            log.warning("setpoint in frame %d ignored", msg.coordinate_frame)
            return
        self.ap.velocity_target(vx, vy, vz, yaw_rate)

    def param_read(self, msg: Any) -> list[Any]:
        names = list(self.params)
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else str(msg.param_id)
        if msg.param_index >= 0:
            name = names[msg.param_index] if msg.param_index < len(names) else ""
        return [self._param(name)] if name in self.params else []  # an unknown name gets no answer, as on both

    def _param(self, name: str) -> Any:
        names = list(self.params)
        return self.enc.param_value_encode(name.encode(), self.params[name], mav.MAV_PARAM_TYPE_REAL32, len(names),
                                           names.index(name))

    def ftp_nak(self, msg: Any) -> Any:
        """Refuses every FTP request (no file system here, and AUTOPILOT_VERSION does not offer FTP)."""
        request = list(msg.payload)
        seq = (request[0] | request[1] << 8) + 1
        payload = [seq & 0xFF, seq >> 8 & 0xFF, request[2], FTP_NAK, 1, request[3], 0, 0, 0, 0, 0, 0,
                   FTP_ERR_UNKNOWN_COMMAND] + [0] * 238
        return self.enc.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(), payload)

    def mode_name(self) -> str:
        return decode_mode(self.kind, heartbeat_custom_mode(self.kind, self.ap.mode))


def _millivolts(state: VehicleState) -> int:
    """A 4S pack: 4 × (3.5 V empty … 4.2 V full)."""
    return round(4 * (3500 + 700 * state.battery_pct / 100.0))
