"""Flight modes of the two autopilots, both ways between a name and what HEARTBEAT and MAV_CMD_DO_SET_MODE carry.

ArduCopter numbers its modes (HEARTBEAT.custom_mode is the number); PX4 packs a main mode and an AUTO sub mode into
custom_mode (main in bits 16–23, sub in bits 24–31). Which table applies is told by HEARTBEAT.autopilot. Pure: no
pymavlink, so the tables are checked on their own.
"""

from __future__ import annotations

from enum import StrEnum

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


class Autopilot(StrEnum):
    ARDUPILOT = "ardupilot"
    PX4 = "px4"


ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "CIRCLE": 7,
    "LAND": 9, "DRIFT": 11, "SPORT": 13, "FLIP": 14, "AUTOTUNE": 15, "POSHOLD": 16, "BRAKE": 17, "THROW": 18,
    "AVOID_ADSB": 19, "GUIDED_NOGPS": 20, "SMART_RTL": 21,
}

PX4_MAIN_MODES: dict[str, int] = {
    "MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7, "RATTITUDE": 8,
}
PX4_AUTO_SUB_MODES: dict[str, int] = {
    "READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6, "FOLLOW_TARGET": 8, "PRECLAND": 9,
}

# What each autopilot calls the modes the backend uses.
CONTROL_MODE = {Autopilot.ARDUPILOT: "GUIDED", Autopilot.PX4: "OFFBOARD"}  # velocity setpoints are obeyed
HOLD_MODE = {Autopilot.ARDUPILOT: "GUIDED", Autopilot.PX4: "AUTO.LOITER"}  # GUIDED holds with a zero setpoint
RTL_MODE = {Autopilot.ARDUPILOT: "RTL", Autopilot.PX4: "AUTO.RTL"}
LAND_MODE = {Autopilot.ARDUPILOT: "LAND", Autopilot.PX4: "AUTO.LAND"}
TAKEOFF_MODE = {Autopilot.ARDUPILOT: "GUIDED", Autopilot.PX4: "AUTO.TAKEOFF"}


class UnknownMode(ValueError):
    pass


def autopilot_of(heartbeat_autopilot: int) -> Autopilot | None:
    """The autopilot a HEARTBEAT's ``autopilot`` field names, or None for one this backend does not fly."""
    return {MAV_AUTOPILOT_ARDUPILOTMEGA: Autopilot.ARDUPILOT, MAV_AUTOPILOT_PX4: Autopilot.PX4}.get(
        heartbeat_autopilot)


def encode_mode(autopilot: Autopilot, name: str) -> tuple[int, int]:
    """(custom_mode, custom_sub_mode) as MAV_CMD_DO_SET_MODE's param2/param3 carry them; HEARTBEAT.custom_mode is
    :func:`heartbeat_custom_mode`. PX4 names a sub mode after a dot: ``AUTO.LOITER``."""
    key = name.upper()
    if autopilot is Autopilot.ARDUPILOT:
        if key not in ARDUCOPTER_MODES:
            raise UnknownMode(f"ArduCopter has no mode {name!r}")
        return ARDUCOPTER_MODES[key], 0
    main, _, sub = key.partition(".")
    if main not in PX4_MAIN_MODES or (sub and (main != "AUTO" or sub not in PX4_AUTO_SUB_MODES)) or key == "AUTO":
        raise UnknownMode(f"PX4 has no mode {name!r}")
    return PX4_MAIN_MODES[main], PX4_AUTO_SUB_MODES[sub] if sub else 0


def heartbeat_custom_mode(autopilot: Autopilot, name: str) -> int:
    main, sub = encode_mode(autopilot, name)
    return main if autopilot is Autopilot.ARDUPILOT else (main << 16) | (sub << 24)


def decode_mode(autopilot: Autopilot, custom_mode: int) -> str:
    """The mode's name from HEARTBEAT.custom_mode; an unknown number reads ``MODE(n)`` rather than failing."""
    if autopilot is Autopilot.ARDUPILOT:
        for name, number in ARDUCOPTER_MODES.items():
            if number == custom_mode:
                return name
        return f"MODE({custom_mode})"
    return decode_px4(custom_mode >> 16 & 0xFF, custom_mode >> 24 & 0xFF)


def decode_px4(main: int, sub: int) -> str:
    """A PX4 mode's name from its main and sub mode (as DO_SET_MODE's param2/param3 or the heartbeat's bytes)."""
    main_name = next((n for n, v in PX4_MAIN_MODES.items() if v == main), None)
    if main_name is None:
        return f"MODE({main},{sub})"
    if main_name != "AUTO":
        return main_name
    sub_name = next((n for n, v in PX4_AUTO_SUB_MODES.items() if v == sub), None)
    return f"AUTO.{sub_name}" if sub_name is not None else f"MODE({main},{sub})"


def decode_set_mode(autopilot: Autopilot, custom_mode: float, custom_sub_mode: float) -> str:
    """The mode a MAV_CMD_DO_SET_MODE asks for (its param2 and param3)."""
    if autopilot is Autopilot.ARDUPILOT:
        return decode_mode(autopilot, int(custom_mode))
    return decode_px4(int(custom_mode), int(custom_sub_mode))
