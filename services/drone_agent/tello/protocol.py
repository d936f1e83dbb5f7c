"""The Tello SDK 2.0 wire format, without sockets: the state string, the replies, and the ``rc`` command.

Units and signs assumed for the state string (the emulator reports the same way): ``pitch``/``roll``/``yaw`` in
degrees, ``yaw`` relative to the heading the Tello had at power-on and positive clockwise seen from above (``cw 90``
adds 90); ``vgx``/``vgy``/``vgz`` in dm/s in the power-on frame with x forward, y right and z down (the Tello's
frame is NED-like: ``agz`` reads about -1000 mg at rest); ``h`` (height above the take-off point) and ``tof``
(distance to the floor) in cm; ``bat`` in %; ``baro`` in m; ``time`` the motors' running time in s; ``templ``/
``temph`` in °C; ``agx``/``agy``/``agz`` in mg.

``rc a b c d``: a = right, b = forward, c = up, d = yaw clockwise, each -100..100 of a full scale that
:data:`RC_FULL_SCALE_MPS` and :data:`RC_FULL_SCALE_YAW_DPS` fix for the backend and the emulator alike.
"""

from __future__ import annotations

import math
import re
from enum import StrEnum

from pydantic import BaseModel, ConfigDict

from services.drone_agent.vehicle import BodyVelocity
from shared.messages import ActionResult

# What rc ±100 means. A real Tello's full stick is faster than this in its default speed; 1 m/s is the speed the
# simulator flies at most, and keeping the gesture pilot's moves well inside the stick range is what matters.
RC_FULL_SCALE_MPS = 1.0
RC_FULL_SCALE_YAW_DPS = 100.0
RC_LIMIT = 100

INT_FIELDS = ("pitch", "roll", "yaw", "vgx", "vgy", "vgz", "templ", "temph", "tof", "h", "bat", "time")
FLOAT_FIELDS = ("baro", "agx", "agy", "agz")


class GarbledState(ValueError):
    """A state datagram that is not a Tello state string; the message says what was wrong."""


class TelloState(BaseModel):
    """One state string, typed; see the module docstring for units and signs."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    pitch: int = 0
    roll: int = 0
    yaw: int = 0
    vgx: int = 0
    vgy: int = 0
    vgz: int = 0
    templ: int = 0
    temph: int = 0
    tof: int = 0
    h: int = 0
    bat: int = 0
    baro: float = 0.0
    time: int = 0
    agx: float = 0.0
    agy: float = 0.0
    agz: float = 0.0


def parse_state(data: bytes | str) -> TelloState:
    """The state string as a :class:`TelloState`; raises :class:`GarbledState` when a field is missing or not a
    number. Fields a Tello EDU adds (mission pads: ``mid``, ``x``, ``y``, ``z``, ``mpry``) are ignored."""
    try:
        text = data.decode("ascii") if isinstance(data, bytes) else data
    except UnicodeDecodeError as exc:
        raise GarbledState(f"not ASCII: {data[:40]!r}") from exc
    fields: dict[str, str] = {}
    for item in text.strip().split(";"):
        if not item:
            continue
        key, sep, value = item.partition(":")
        if not sep:
            raise GarbledState(f"field {item[:20]!r} has no ':' in {text[:80]!r}")
        fields[key.strip()] = value.strip()
    missing = [k for k in (*INT_FIELDS, *FLOAT_FIELDS) if k not in fields]
    if missing:
        raise GarbledState(f"missing {', '.join(missing)} in {text[:80]!r}")
    values: dict[str, int | float] = {}
    for key in INT_FIELDS:
        values[key] = _number(key, fields[key], int)
    for key in FLOAT_FIELDS:
        values[key] = _number(key, fields[key], float)
    return TelloState.model_validate(values)


def _number(key: str, text: str, kind: type[int] | type[float]) -> int | float:
    try:
        value = kind(text)
    except ValueError as exc:
        raise GarbledState(f"{key} is {text[:20]!r}, not a number") from exc
    if isinstance(value, float) and not math.isfinite(value):
        raise GarbledState(f"{key} is {text[:20]!r}")
    return value


def format_state(state: TelloState) -> bytes:
    """The state string as a Tello sends it (the emulator's side)."""
    s = state
    return (f"pitch:{s.pitch:d};roll:{s.roll:d};yaw:{s.yaw:d};vgx:{s.vgx:d};vgy:{s.vgy:d};vgz:{s.vgz:d};"
            f"templ:{s.templ:d};temph:{s.temph:d};tof:{s.tof:d};h:{s.h:d};bat:{s.bat:d};baro:{s.baro:.2f};"
            f"time:{s.time:d};agx:{s.agx:.2f};agy:{s.agy:.2f};agz:{s.agz:.2f};\r\n").encode("ascii")


class ReplyKind(StrEnum):
    OK = "ok"
    ERROR = "error"
    VALUE = "value"  # the answer to a read command (``battery?`` → ``87``)
    UNKNOWN_COMMAND = "unknown_command"
    TIMEOUT = "timeout"  # no answer within the time-out


class TelloReply(BaseModel):
    """A reply datagram, classified; ``text`` keeps the Tello's own words (``error Motor stop``)."""

    model_config = ConfigDict(frozen=True)

    kind: ReplyKind
    text: str = ""

    @property
    def ok(self) -> bool:
        return self.kind is ReplyKind.OK


TIMED_OUT = TelloReply(kind=ReplyKind.TIMEOUT, text="no reply")


def parse_reply(data: bytes) -> TelloReply:
    text = data.decode("utf-8", errors="replace").strip()
    lowered = text.lower()
    if lowered == "ok":
        return TelloReply(kind=ReplyKind.OK, text=text)
    if lowered.startswith("error") or lowered == "false":
        return TelloReply(kind=ReplyKind.ERROR, text=text)
    if lowered.startswith("unknown command"):
        return TelloReply(kind=ReplyKind.UNKNOWN_COMMAND, text=text)
    return TelloReply(kind=ReplyKind.VALUE, text=text)


_BATTERY_WORDS = re.compile(r"batter|low power|power low", re.IGNORECASE)


def action_result(reply: TelloReply, *, battery_low: bool = False) -> ActionResult:
    """The typed result of an action's reply. A Tello gives no reason when it refuses to take off on a low battery
    (a bare ``error``, or ``error Motor stop``), so ``battery_low`` (what its state string said) names the cause."""
    match reply.kind:
        case ReplyKind.OK:
            return ActionResult.ACCEPTED
        case ReplyKind.VALUE:
            # A Tello answers an action "ok" or "error …"; anything else (a stray read reply, a garbled datagram)
            # is no yes, and the flight state already reads it so (TelloVehicle._answered takes off only on "ok").
            return ActionResult.FAILED
        case ReplyKind.TIMEOUT:
            return ActionResult.TIMEOUT
        case ReplyKind.UNKNOWN_COMMAND:
            return ActionResult.UNSUPPORTED
        case ReplyKind.ERROR:
            if battery_low or _BATTERY_WORDS.search(reply.text):
                return ActionResult.DENIED_BATTERY
            return ActionResult.FAILED


def _stick(value: float, full_scale: float) -> int:
    return max(-RC_LIMIT, min(RC_LIMIT, round(value / full_scale * RC_LIMIT)))


def rc_sticks(setpoint: BodyVelocity) -> tuple[int, int, int, int]:
    """The four ``rc`` channels for a body-frame setpoint, clamped to ±100."""
    return (_stick(-setpoint.left, RC_FULL_SCALE_MPS), _stick(setpoint.forward, RC_FULL_SCALE_MPS),
            _stick(setpoint.up, RC_FULL_SCALE_MPS), _stick(-math.degrees(setpoint.yaw_rate), RC_FULL_SCALE_YAW_DPS))


def sticks_velocity(sticks: tuple[int, int, int, int]) -> BodyVelocity:
    """The body-frame setpoint the four channels stand for (what a Tello flies, and what the backend applied)."""
    a, b, c, d = (max(-RC_LIMIT, min(RC_LIMIT, v)) / RC_LIMIT for v in sticks)
    return BodyVelocity(forward=b * RC_FULL_SCALE_MPS, left=-a * RC_FULL_SCALE_MPS, up=c * RC_FULL_SCALE_MPS,
                        yaw_rate=-math.radians(d * RC_FULL_SCALE_YAW_DPS))


def format_rc(sticks: tuple[int, int, int, int]) -> str:
    return "rc {} {} {} {}".format(*sticks)


def parse_rc(command: str) -> tuple[int, int, int, int] | None:
    """The channels of an ``rc a b c d`` command, or None when it is not one."""
    parts = command.split()
    if len(parts) != 5 or parts[0] != "rc":
        return None
    try:
        a, b, c, d = (int(float(p)) for p in parts[1:])
    except (ValueError, OverflowError):  # OverflowError: "inf" is a float but no int
        return None
    return a, b, c, d
