"""The vehicle interface every backend (sim, Tello, MAVLink) implements.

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

from shared.messages import FlightState

__all__ = ["Camera", "CameraImage", "FlightState", "Vehicle", "VehicleState", "body_to_world", "world_to_body"]


def body_to_world(forward: float, left: float, yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return forward * c - left * s, forward * s + left * c


def world_to_body(vx: float, vy: float, yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return vx * c + vy * s, -vx * s + vy * c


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


@runtime_checkable
class Vehicle(Protocol):
    """Small on purpose: each call is a setpoint; the backend owns its own control loop."""

    def takeoff(self) -> None: ...
    def land(self) -> None: ...
    def hover(self) -> None: ...
    def return_home(self) -> None: ...
    def set_body_velocity(self, forward: float, left: float, up: float, yaw_rate: float = 0.0) -> None: ...
    def state(self) -> VehicleState: ...
    def close(self) -> None: ...


class CameraImage(BaseModel):
    """One captured image; ``synthetic_landmarks`` is set only when no photo imagery is available."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)

    bgr: np.ndarray
    capture_ns: int
    synthetic_landmarks: list[tuple[float, float]] | None = None


@runtime_checkable
class Camera(Protocol):
    hfov_deg: float  # horizontal field of view, sent with every frame

    def read(self) -> CameraImage | None: ...
