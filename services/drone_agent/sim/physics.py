"""The simulated quadrotor's physics and flight phases, driven by :class:`~services.drone_agent.sim.vehicle.SimVehicle`.

The model is what a gesture pilot notices on a small indoor drone such as a DJI Tello, not a rigid-body
simulation: velocity setpoints (body frame, like the Tello SDK's ``rc``) are tracked with a first-order
lag and an acceleration limit, speeds are clipped to Tello-like limits, gusts push the drone about, and an
optical-flow style position hold keeps it in place when no motion is asked for. Takeoff, landing and
return-home are timed phases with their own state. The model is the ground truth; it has no clock and no lock
of its own (the vehicle around it has both).

Frames follow :mod:`services.drone_agent.vehicle`: world x forward from the operator, y to the
operator's left, z up, operator at the origin. Yaw is the angle of the body's forward axis from world +x,
counter-clockwise seen from above; body left is forward turned +90°. Facing the operator from (d, 0, z) is
yaw = π, so body forward is world -x and body left is world -y (the operator's right).
"""

from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.vehicle import FlightState, VehicleState, body_to_world

log = logging.getLogger("skyhand.sim.vehicle")

# A cylinder around the operator; the sim does not stop a drone from flying into it, it only says so.
OPERATOR_RADIUS_M = 0.35
OPERATOR_HEIGHT_M = 1.9
AIRBORNE = frozenset({FlightState.TAKING_OFF, FlightState.FLYING, FlightState.LANDING, FlightState.RETURNING})


class SimVehicleConfig(BaseModel):
    """Every number of the model. Defaults are Tello-like; all speeds are over ground (world frame)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    home_m: tuple[float, float, float] = (2.0, 0.0, 0.0)
    # Start in the air above home at takeoff_altitude_m, hovering (a scenario that begins mid-flight).
    start_flying: bool = False
    seed: int = 0
    physics_hz: float = Field(100.0, gt=0.0)

    # Velocity tracking: v̇ = (v_sp - v) / τ, clipped to the acceleration limits.
    velocity_time_constant_s: float = Field(0.3, gt=0.0)
    max_accel_xy_mps2: float = Field(2.5, gt=0.0)
    max_accel_z_mps2: float = Field(2.0, gt=0.0)
    max_speed_xy_mps: float = Field(1.0, gt=0.0)
    max_speed_z_mps: float = Field(0.8, gt=0.0)
    max_yaw_rate_rps: float = Field(math.radians(100.0), gt=0.0)
    yaw_gain_per_s: float = Field(3.0, gt=0.0)
    # The onboard yaw loop turns the nose (and camera) to the operator unless a yaw rate is commanded.
    face_operator: bool = True
    # A last line of defence against a runaway setpoint: with no set_body_velocity call for this long the
    # drone stops and holds. Well above the commander's re-send interval (moves are re-sent every slot) so
    # it never cuts a held gesture short; the agent's executor ends moves itself. None keeps a setpoint
    # forever, like the Tello's rc.
    setpoint_timeout_s: float | None = Field(3.0, gt=0.0)

    # Flight phases.
    takeoff_altitude_m: float = Field(1.0, gt=0.0)
    takeoff_spool_s: float = Field(1.0, ge=0.0)
    takeoff_climb_mps: float = Field(0.6, gt=0.0)
    land_descent_mps: float = Field(0.5, gt=0.0)
    touchdown_s: float = Field(0.5, ge=0.0)
    return_speed_mps: float = Field(0.7, gt=0.0)
    return_arrive_m: float = Field(0.1, gt=0.0)
    min_altitude_m: float = Field(0.3, ge=0.0)
    max_altitude_m: float = Field(3.0, gt=0.0)

    # Position hold (optical flow + ToF on a Tello): when a group of axes (xy, z) has a zero setpoint the
    # drone brakes, latches the position where it stopped and steers back to it.
    position_hold: bool = True
    hold_gain_per_s: float = Field(1.5, gt=0.0)
    hold_max_speed_mps: float = Field(0.3, gt=0.0)
    hold_capture_speed_mps: float = Field(0.1, gt=0.0)

    # Wind: an Ornstein–Uhlenbeck wind velocity, felt as an acceleration ``coupling · wind``.
    wind_sigma_mps: float = Field(0.5, ge=0.0)
    wind_tau_s: float = Field(2.0, gt=0.0)
    wind_coupling_per_s: float = Field(0.5, ge=0.0)
    wind_vertical_ratio: float = Field(0.3, ge=0.0)
    # The flight controller's integrator learns a steady push within about this time, so a gust moves the
    # drone before it is cancelled but a steady wind does not make it slower or faster than asked.
    disturbance_rejection_s: float = Field(1.0, gt=0.0)

    # Battery: a Tello flies about 13 minutes on a charge and loses a little sitting on the ground.
    battery_start_pct: float = Field(100.0, ge=0.0, le=100.0)
    battery_drain_flying_pct_per_s: float = Field(0.12, ge=0.0)
    battery_drain_idle_pct_per_s: float = Field(0.005, ge=0.0)
    # Below this the drone refuses takeoff and, in flight, lands where it is.
    battery_land_pct: float = Field(5.0, ge=0.0, le=100.0)


def wrap_angle(a: float) -> float:
    """An angle in [-π, π)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_facing_operator(position: tuple[float, float, float] | np.ndarray) -> float:
    """The yaw whose forward axis points from ``position`` at the operator (the world origin)."""
    return math.atan2(-float(position[1]), -float(position[0]))


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit else v


class PositionHold:
    """Position hold (optical flow + ToF on a Tello): when a group of axes (xy, z) has a zero setpoint the drone
    brakes, latches the position where it stopped and steers back to it."""

    def __init__(self, config: SimVehicleConfig) -> None:
        self.config = config
        self.xy: np.ndarray | None = None
        self.z: float | None = None

    def release(self) -> None:
        self.xy = None
        self.z = None

    def toward(self, pos: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
        c = self.config
        return _clip_norm(c.hold_gain_per_s * (target_xy - pos[:2]), c.hold_max_speed_mps)

    def xy_setpoint(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        c = self.config
        if not c.position_hold:
            return np.zeros(2)
        if self.xy is None:
            # Brake first and latch where the drone actually stops, not where the stick was released.
            if float(np.linalg.norm(vel[:2])) < c.hold_capture_speed_mps:
                self.xy = pos[:2].copy()
            return np.zeros(2)
        return self.toward(pos, self.xy)

    def z_setpoint(self, pos: np.ndarray, vel: np.ndarray) -> float:
        c = self.config
        if not c.position_hold:
            return 0.0
        if self.z is None:
            if abs(vel[2]) < c.hold_capture_speed_mps:
                self.z = float(pos[2])
            return 0.0
        return float(np.clip(c.hold_gain_per_s * (self.z - pos[2]), -c.hold_max_speed_mps, c.hold_max_speed_mps))


class FlightModel:
    """The quadrotor's state and physics; see the module docstring. Not thread-safe: its vehicle locks around it."""

    def __init__(self, config: SimVehicleConfig) -> None:
        self.config = c = config
        if c.min_altitude_m >= c.max_altitude_m:
            raise ValueError(f"min_altitude_m {c.min_altitude_m} must be below "
                             f"max_altitude_m {c.max_altitude_m}")
        self._rng = np.random.default_rng(c.seed)
        self._home = np.array(c.home_m, dtype=float)
        self._pos = self._home.copy()
        self._pos[2] = max(0.0, self._pos[2])
        self._vel = np.zeros(3)
        self._yaw = yaw_facing_operator(self._pos) if math.hypot(*self._pos[:2]) > 1e-6 else 0.0
        self._wind = np.zeros(3)
        self._dist_est = np.zeros(3)
        self.battery_pct = c.battery_start_pct
        self.flight_state = FlightState.LANDED
        if c.start_flying:
            self._pos[2] = c.takeoff_altitude_m
            self.flight_state = FlightState.FLYING
        self.time_s = 0.0
        self._phase_t = 0.0  # time spent in the current phase (spool-up, touchdown)
        self._sp_body = (0.0, 0.0, 0.0)  # forward, left, up
        self._sp_yaw_rate = 0.0
        self._sp_time: float | None = None
        self._hold = PositionHold(c)
        self._takeoff_xy = self._pos[:2].copy()
        self._return_z = 0.0
        self._touched_down = False
        self._in_operator_space = False
        # Refused commands and phase changes, so a test or a log can tell why nothing happened.
        self.events: deque[tuple[float, str]] = deque(maxlen=200)

    # ------------------------------------------------------------------ what the vehicle asks of it
    def begin_takeoff(self) -> None:
        self._enter(FlightState.TAKING_OFF)
        self._takeoff_xy = self._pos[:2].copy()

    def begin_landing(self) -> None:
        self._enter(FlightState.LANDING)

    def begin_return(self) -> None:
        self._return_z = float(np.clip(self._pos[2], self.config.min_altitude_m, self.config.max_altitude_m))
        self._enter(FlightState.RETURNING)

    def set_setpoint(self, body: tuple[float, float, float], yaw_rate: float) -> None:
        self._sp_body = body
        self._sp_yaw_rate = yaw_rate
        self._sp_time = self.time_s

    def state(self) -> VehicleState:
        return VehicleState(
            flight_state=self.flight_state,
            position_m=(float(self._pos[0]), float(self._pos[1]), float(self._pos[2])),
            velocity_mps=(float(self._vel[0]), float(self._vel[1]), float(self._vel[2])),
            yaw_rad=self._yaw,
            battery_pct=float(np.clip(self.battery_pct, 0.0, 100.0)),
            home_m=(float(self._home[0]), float(self._home[1]), float(self._home[2])),
            time_s=self.time_s,
        )

    def advance(self, dt: float) -> None:
        """Advance by ``dt`` seconds, in sub-steps of at most 1/physics_hz."""
        if dt < 0 or not math.isfinite(dt):
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        max_dt = 1.0 / self.config.physics_hz
        n = max(1, math.ceil(dt / max_dt - 1e-9))
        for _ in range(n):
            self._substep(dt / n)

    # ------------------------------------------------------------------ physics
    def event(self, text: str) -> None:
        self.events.append((self.time_s, text))
        log.debug("t=%.2f %s", self.time_s, text)

    def _enter(self, state: FlightState) -> None:
        self.event(f"{self.flight_state} -> {state}")
        self.flight_state = state
        self._phase_t = 0.0
        # Hold points and setpoints belong to the phase that set them; a new phase starts from rest.
        self._hold.release()
        self._sp_body = (0.0, 0.0, 0.0)
        self._sp_yaw_rate = 0.0
        self._sp_time = None
        self._touched_down = False

    def _substep(self, dt: float) -> None:
        c = self.config
        self.time_s += dt
        self._phase_t += dt
        self._step_wind(dt)
        airborne = self.flight_state in AIRBORNE
        self.battery_pct = max(0.0, self.battery_pct - dt * (c.battery_drain_flying_pct_per_s if airborne
                                                             else c.battery_drain_idle_pct_per_s))
        if airborne and self.flight_state is not FlightState.LANDING and self.battery_pct <= c.battery_land_pct:
            self.event(f"battery {self.battery_pct:.1f}%: landing")
            self._enter(FlightState.LANDING)

        if self.flight_state is FlightState.LANDED:
            self._vel[:] = 0.0
            self._dist_est[:] = 0.0
            return
        if self.flight_state is FlightState.TAKING_OFF and self._phase_t < c.takeoff_spool_s:
            return  # motors spooling up, still on the ground
        if self.flight_state is FlightState.LANDING and self._touched_down:
            self._vel[:] = 0.0  # on the ground, motors spinning down
            if self._phase_t >= c.touchdown_s:
                self._enter(FlightState.LANDED)
            return

        v_sp_xy, v_sp_z, yaw_rate_cmd = self._phase_setpoint()
        if self.flight_state in (FlightState.FLYING, FlightState.RETURNING):
            # Soft floor and ceiling: the allowed climb/descent rate shrinks to zero at the limit.
            k = 2.0
            v_sp_z = float(np.clip(v_sp_z, k * (c.min_altitude_m - self._pos[2]),
                                   k * (c.max_altitude_m - self._pos[2])))
        v_sp_xy = _clip_norm(v_sp_xy, c.max_speed_xy_mps)
        v_sp_z = float(np.clip(v_sp_z, -c.max_speed_z_mps, c.max_speed_z_mps))

        tau = c.velocity_time_constant_s
        disturbance = c.wind_coupling_per_s * self._wind
        self._dist_est += (disturbance - self._dist_est) * min(1.0, dt / c.disturbance_rejection_s)
        acc_xy = _clip_norm((v_sp_xy - self._vel[:2]) / tau - self._dist_est[:2], c.max_accel_xy_mps2)
        acc_z = float(np.clip((v_sp_z - self._vel[2]) / tau - self._dist_est[2],
                              -c.max_accel_z_mps2, c.max_accel_z_mps2))
        self._vel += (np.array([acc_xy[0], acc_xy[1], acc_z]) + disturbance) * dt
        self._pos += self._vel * dt

        if self.flight_state in (FlightState.FLYING, FlightState.RETURNING):
            # The hard limits catch what the lag carries past the soft ones.
            clamped = float(np.clip(self._pos[2], c.min_altitude_m, c.max_altitude_m))
            if clamped != self._pos[2]:
                self._pos[2] = clamped
                self._vel[2] = 0.0
        if self._pos[2] <= 0.0:
            self._pos[2] = 0.0
            self._vel[2] = max(0.0, self._vel[2])
            if self.flight_state is FlightState.LANDING:
                self._phase_t = 0.0  # the touchdown timer starts at contact
                self._touched_down = True
                self._vel[:] = 0.0

        if math.hypot(self._pos[0], self._pos[1]) < OPERATOR_RADIUS_M and self._pos[2] < OPERATOR_HEIGHT_M:
            if not self._in_operator_space:
                self.event(f"entered the operator's space at {np.round(self._pos, 2).tolist()}")
            self._in_operator_space = True
        else:
            self._in_operator_space = False

        rate = float(np.clip(yaw_rate_cmd, -c.max_yaw_rate_rps, c.max_yaw_rate_rps))
        self._yaw = wrap_angle(self._yaw + rate * dt)

        if self.flight_state is FlightState.TAKING_OFF:
            if abs(c.takeoff_altitude_m - self._pos[2]) < 0.03 and abs(self._vel[2]) < 0.1:
                self._enter(FlightState.FLYING)
        elif self.flight_state is FlightState.RETURNING:
            dist = float(np.linalg.norm(self._home[:2] - self._pos[:2]))
            if dist < c.return_arrive_m and float(np.linalg.norm(self._vel[:2])) < 0.15:
                self._enter(FlightState.LANDING)

    def _step_wind(self, dt: float) -> None:
        c = self.config
        if c.wind_sigma_mps <= 0.0:
            return
        # Exact OU discretisation: stationary std is wind_sigma_mps for any dt.
        a = math.exp(-dt / c.wind_tau_s)
        b = c.wind_sigma_mps * math.sqrt(1.0 - a * a)
        scale = np.array([1.0, 1.0, c.wind_vertical_ratio])
        self._wind = a * self._wind + b * scale * self._rng.standard_normal(3)

    def _phase_setpoint(self) -> tuple[np.ndarray, float, float]:
        """World-frame velocity setpoint (xy, z) and yaw rate for the current phase."""
        c = self.config
        if self.flight_state is FlightState.TAKING_OFF:
            xy = self._hold.toward(self._pos, self._takeoff_xy)
            z = min(c.takeoff_climb_mps, 1.5 * (c.takeoff_altitude_m - self._pos[2]))
            return xy, z, self._auto_yaw_rate()
        if self.flight_state is FlightState.LANDING:
            xy = self._hold.xy_setpoint(self._pos, self._vel)
            # Slow down over the last 30 cm, as a Tello does, so touchdown is gentle.
            z = -max(0.15, min(c.land_descent_mps, 1.5 * self._pos[2]))
            return xy, z, self._auto_yaw_rate()
        if self.flight_state is FlightState.RETURNING:
            to_home = self._home[:2] - self._pos[:2]
            dist = float(np.linalg.norm(to_home))
            speed = min(c.return_speed_mps, 1.0 * dist)
            xy = to_home * (speed / dist) if dist > 1e-9 else np.zeros(2)
            z = 1.5 * (self._return_z - self._pos[2])
            return xy, z, self._auto_yaw_rate()

        # FLYING: obey the setpoint unless it went stale.
        forward, left, up = self._sp_body
        yaw_rate = self._sp_yaw_rate
        if (c.setpoint_timeout_s is not None and self._sp_time is not None
                and self.time_s - self._sp_time > c.setpoint_timeout_s):
            if any(v != 0.0 for v in (forward, left, up, yaw_rate)):
                self.event("setpoint timed out: hovering")
            forward = left = up = yaw_rate = 0.0
            self._sp_body = (0.0, 0.0, 0.0)
            self._sp_yaw_rate = 0.0
        if forward == 0.0 and left == 0.0:
            xy = self._hold.xy_setpoint(self._pos, self._vel)
        else:
            self._hold.xy = None
            xy = np.array(body_to_world(forward, left, self._yaw))
        if up == 0.0:
            z = self._hold.z_setpoint(self._pos, self._vel)
        else:
            self._hold.z = None
            z = up
        return xy, z, yaw_rate if yaw_rate != 0.0 else self._auto_yaw_rate()

    def _auto_yaw_rate(self) -> float:
        c = self.config
        if not c.face_operator or math.hypot(self._pos[0], self._pos[1]) < 0.3:
            return 0.0  # right above the operator the bearing is meaningless
        err = wrap_angle(yaw_facing_operator(self._pos) - self._yaw)
        return c.yaw_gain_per_s * err
