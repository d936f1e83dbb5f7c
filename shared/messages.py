"""Every message that crosses the bus. Pydantic models, encoded by shared.codec.

Each message carries the schema version, its kind, the drone id, the sender's sequence number and
``stamp_ns``: the capture time of the camera frame it derives from (wall clock, ns since the epoch),
so any consumer can compute the age of what it acts on and drop stale data.
"""

from __future__ import annotations

import time
from enum import StrEnum
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_VERSION = 1


def now_ns() -> int:
    return time.time_ns()


class Message(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    schema_version: int = SCHEMA_VERSION
    kind: str
    drone: str
    seq: Annotated[int, Field(ge=0)]
    stamp_ns: Annotated[int, Field(ge=0)]
    sender: str = ""

    def age_s(self, at_ns: int | None = None) -> float:
        return ((at_ns if at_ns is not None else now_ns()) - self.stamp_ns) / 1e9


class Frame(Message):
    kind: Literal["frame"] = "frame"
    width: int
    height: int
    jpeg: bytes
    publish_ns: int
    # The camera's horizontal field of view: with the width it gives the focal length that turns a hand's pixel
    # size into a distance (the DJI Tello's 82.6° by default).
    hfov_deg: float = Field(82.6, gt=0.0, lt=180.0)
    # Set only by the simulator when it has no photos: the landmarks it would have drawn.
    synthetic_landmarks: list[tuple[float, float]] | None = None


class FlightState(StrEnum):
    LANDED = "landed"
    TAKING_OFF = "taking_off"
    FLYING = "flying"
    LANDING = "landing"
    RETURNING = "returning"


class Telemetry(Message):
    kind: Literal["telemetry"] = "telemetry"
    flight_state: FlightState
    position_m: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    yaw_rad: float
    battery_pct: float
    home_m: tuple[float, float, float]
    distance_to_operator_m: float
    active_action: str
    safety_override: str | None = None
    failsafe: str | None = None
    # Simulator only: the scenario's progress, so a recorder knows when the flight is over.
    scenario_step: int | None = None
    scenario_done: bool = False
    scenario_failed: str | None = None
    imagery: str | None = None


class Hand(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    gesture: str
    score: float
    handedness: str
    box_px: tuple[float, float, float, float]
    landmarks: list[tuple[float, float, float]]


NO_HAND = "none"  # Gesture.gesture of a frame in which no hand was found


class Gesture(Message):
    """One processed frame. ``gesture`` is ``none`` (NO_HAND) when no hand was found."""

    kind: Literal["gesture"] = "gesture"
    frame_seq: int
    gesture: str
    score: float
    hands: list[Hand] = Field(default_factory=list)
    frame_publish_ns: int
    received_ns: int
    publish_ns: int
    timings_ms: dict[str, float] = Field(default_factory=dict)
    worker: str
    model_hash: str = ""
    # Camera–operator distance estimated from the first hand's size (None: no hand), for the commander's range guard.
    operator_distance_m: float | None = None
    # The same as if that hand were an open one whatever it was read as: the farthest the operator can be (a hand
    # misread as a fist reads about half as far), for the commander's rules that trust a near operator.
    operator_distance_max_m: float | None = None


class Action(StrEnum):
    TAKEOFF = "takeoff"
    LAND = "land"
    HOVER = "hover"
    MOVE = "move"
    RETURN_HOME = "return_home"


class Command(Message):
    """A flight command in the operator's frame (forward = away from the operator, left = their left).

    ``stamp_ns`` is the capture time of the newest frame that voted for it; ``ttl_ms`` bounds how
    long after ``publish_ns`` it may still be executed.
    """

    kind: Literal["command"] = "command"
    action: Action
    name: str
    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    duration_s: float = 0.0
    ttl_ms: int = 500
    slot: int = 0
    gesture: str = ""
    votes: int = 0
    last_gesture_received_ns: int = 0
    publish_ns: int


class CommandAck(Message):
    kind: Literal["command_ack"] = "command_ack"
    command_seq: int
    command_sender: str
    name: str
    accepted: bool
    reason: str = ""
    command_publish_ns: int
    received_ns: int


class SafetyLevel(StrEnum):
    NOMINAL = "nominal"
    HOVER = "hover"
    LAND = "land"
    RETURN_HOME = "return_home"


class Safety(Message):
    kind: Literal["safety"] = "safety"
    level: SafetyLevel
    reason: str = ""
    since_ns: int = 0


class ModelUpdate(Message):
    """A gesture classifier offered to the running vision workers: ONNX bytes, labels and their checksum."""

    kind: Literal["model_update"] = "model_update"
    onnx: bytes
    labels: list[str]
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    card: dict = Field(default_factory=dict)


class ModelStatus(Message):
    """A worker's answer to an offered model, and the model it uses from now on."""

    kind: Literal["model_status"] = "model_status"
    worker: str
    offered_sha256: str
    accepted: bool
    reason: str = ""
    model_hash: str


KINDS: dict[str, type[Message]] = {
    "frame": Frame,
    "telemetry": Telemetry,
    "gesture": Gesture,
    "command": Command,
    "command_ack": CommandAck,
    "safety": Safety,
    "model_update": ModelUpdate,
    "model_status": ModelStatus,
}
