"""The vehicle interface every backend (sim, Tello, MAVLink) implements.

One object per vehicle, as MAVSDK's ``System``: an explicit lifecycle (``connect``, ``is_connected``, ``close``) as
LeRobot's ``Robot`` has, actions that each answer with a typed :class:`~shared.messages.ActionResult`, a velocity
setpoint that answers with what the backend actually applied after its own limits, the state, and the camera.
Whatever a backend must do regularly (the simulator: let its operator react; a Tello: its keep-alive) happens in
``poll``, which the drone agent calls every camera period.

Frames of reference
-------------------
World: x, y, z in metres, right-handed and z up, with the operator standing at the origin facing +x.
So, from the operator's point of view: forward = +x (away from the operator), left = +y (the operator's
left), up = +z.  The drone keeps facing its operator, so its body frame is turned half a circle from the
operator's: the body's forward axis points back at the operator.

The interface speaks the body frame, like the Tello SDK's ``rc`` command and MAVLink's BODY_NED
velocity targets; the drone agent turns operator-frame commands into body-frame setpoints.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.messages import Action, ActionResult, FlightState, ScenarioStatus

__all__ = ["ActionOutcome", "ActionResult", "BodyVelocity", "Camera", "CameraImage", "FlightState", "LateOutcomes",
           "ScenarioReporter", "Vehicle", "VehicleState", "body_to_world", "world_to_body"]


def body_to_world(forward: float, left: float, yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return forward * c - left * s, forward * s + left * c


def world_to_body(vx: float, vy: float, yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return vx * c + vy * s, -vx * s + vy * c


class BodyVelocity(BaseModel):
    """A body-frame velocity setpoint: metres per second along the body's axes, and a yaw rate in radians per second
    (0: the vehicle keeps its own heading, facing the operator where it can)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    forward: float = 0.0
    left: float = 0.0
    up: float = 0.0
    yaw_rate: float = 0.0


class VehicleState(BaseModel):
    """What a backend knows about itself; in the sim, ``position_m`` is the ground truth."""

    model_config = ConfigDict(frozen=True)

    flight_state: FlightState
    position_m: tuple[float, float, float]
    velocity_mps: tuple[float, float, float]
    yaw_rad: float
    battery_pct: float = Field(ge=0.0, le=100.0)
    home_m: tuple[float, float, float]
    time_s: float
    # How old the vehicle's latest report of where it is was at ``time_s``: 0 while reports flow (and for a backend
    # that always knows, or has heard none yet); growing while they are lost, when position_m is the last one known.
    state_age_s: float = Field(0.0, ge=0.0)


class CameraImage(BaseModel):
    """One captured image; ``landmarks_px`` is set only by a camera that already knows where the hand is (the
    simulator's landmark templates), as :class:`shared.messages.Frame` carries it."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)

    bgr: np.ndarray
    capture_ns: int
    landmarks_px: list[tuple[float, float]] | None = None


@runtime_checkable
class Camera(Protocol):
    """The vehicle's camera; read from the agent's camera loop while the vehicle is commanded from other threads."""

    @property
    def hfov_deg(self) -> float:
        """The horizontal field of view, sent with every frame."""
        ...

    def read(self) -> CameraImage | None:
        """The next image when one is due, else None (the agent calls this at its frame rate)."""
        ...


@runtime_checkable
class StreamingCamera(Protocol):
    """A camera whose images arrive by themselves (a video stream, a capture thread): the agent waits for the next
    one instead of polling at its frame rate, so an image is published as soon as it is there, not up to a frame
    period later."""

    def wait_new(self, timeout_s: float) -> bool:
        """True once an image not yet read is there; False after ``timeout_s`` without one."""
        ...


@runtime_checkable
class Vehicle(Protocol):
    """Small on purpose: each call is a setpoint; the backend owns its own control loop."""

    def connect(self) -> None:
        """Start talking to the vehicle (the simulator: start its clock). Called once the bus is up."""
        ...

    @property
    def is_connected(self) -> bool: ...

    def close(self) -> None:
        """Let go of the vehicle; closing twice is harmless."""
        ...

    def poll(self, now_s: float) -> None:
        """The backend's regular work, once a camera period; ``now_s`` is the agent's monotonic clock."""
        ...

    def takeoff(self) -> ActionResult: ...
    def land(self) -> ActionResult: ...
    def hover(self) -> ActionResult: ...
    def return_home(self) -> ActionResult: ...

    def set_body_velocity(self, setpoint: BodyVelocity) -> BodyVelocity:
        """Fly ``setpoint`` until the next one; returns what the vehicle applies after its own limits."""
        ...

    def state(self) -> VehicleState: ...

    @property
    def camera(self) -> Camera: ...


@runtime_checkable
class ScenarioReporter(Protocol):
    """A backend that flies a scripted scenario (the simulator): the agent publishes its progress on its own key."""

    def scenario_status(self, stamp_ns: int) -> ScenarioStatus: ...


class ActionOutcome(BaseModel):
    """How an action ended that a vehicle answered only after its call returned (a Tello answers ``takeoff`` once
    it has climbed; an autopilot may refuse a mode later): the action's name, the typed result, and the vehicle's
    own words."""

    model_config = ConfigDict(frozen=True)

    action: Action
    result: ActionResult
    reason: str = ""


@runtime_checkable
class LateOutcomes(Protocol):
    """A backend whose actions may end after the call returned ACCEPTED (it waits a short while, not for the whole
    manoeuvre, so the agent's loops never stall): the agent drains the outcomes that are not plain success at each
    telemetry tick and publishes each on ``cmd/ack`` as the acknowledgement of the command that started it."""

    def outcomes(self) -> list[ActionOutcome]:
        """The outcomes since the last call, oldest first (each returned once)."""
        ...
