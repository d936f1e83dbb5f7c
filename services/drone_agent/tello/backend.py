"""A DJI Tello as a vehicle backend (``vehicle: tello``), over the SDK 2.0's UDP ports; the drone agent owns the
sockets and threads (:mod:`.link`, :mod:`.video`).

Settings, under ``tello:`` in the drone agent's: the Tello's address (192.168.10.1 on its own Wi-Fi) and ports, the
local address the state and video ports are bound on, the time-outs, the ``rc`` rate and the keep-alive, and where
the Tello stands in the world: ``home_m`` and ``power_on_yaw_deg``, the world yaw of the heading it had when switched
on (180: set down facing the operator). A Tello knows no position: x and y are dead-reckoned from its velocity, z is
its height. It has no return-to-home either: the backend flies back to ``home_m`` with ``rc`` and lands.

Actions never hold the agent long: ``takeoff`` and ``land`` wait ``action_wait_s`` for the reply; a Tello answers
them only once done, so they are then ACCEPTED, and a later error or time-out comes out of :meth:`outcomes`.
"""

from __future__ import annotations

import logging
import math
import threading
import time

from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.backends import Backend
from services.drone_agent.sim.physics import wrap_angle, yaw_facing_operator
from services.drone_agent.tello.link import Pending, TelloLink
from services.drone_agent.tello.protocol import (
    RC_FULL_SCALE_YAW_DPS,
    GarbledState,
    ReplyKind,
    TelloState,
    action_result,
    format_rc,
    parse_state,
    rc_sticks,
    sticks_velocity,
)
from services.drone_agent.tello.video import TelloVideo
from services.drone_agent.vehicle import (
    ActionOutcome,
    ActionResult,
    BodyVelocity,
    FlightState,
    VehicleState,
    body_to_world,
    world_to_body,
)
from shared.messages import Action

log = logging.getLogger("skyhand.tello")


class TelloConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = "192.168.10.1"
    command_port: int = Field(8889, gt=0, le=65535)
    state_port: int = Field(8890, gt=0, le=65535)  # bound here: the Tello sends its state to this port
    video_port: int = Field(11111, gt=0, le=65535)  # bound here: the Tello sends its video to this port
    bind: str = "0.0.0.0"
    reply_timeout_s: float = Field(7.0, gt=0)  # a command's reply
    manoeuvre_timeout_s: float = Field(20.0, gt=0)  # takeoff and land are answered once done
    action_wait_s: float = Field(0.5, ge=0)
    max_commands_per_s: float = Field(10.0, gt=0, le=10)
    rc_hz: float = Field(10.0, gt=0, le=10)
    keepalive_s: float = Field(5.0, gt=0, lt=15)  # a Tello lands itself after 15 s without a command
    state_loss_s: float = Field(1.0, gt=0)
    takeoff_min_battery_pct: float = Field(10.0, ge=0, le=100)  # a Tello refuses to take off below about this
    home_m: tuple[float, float, float] = (2.0, 0.0, 0.0)
    power_on_yaw_deg: float = 180.0
    face_operator: bool = False  # turn the nose to the operator whenever no yaw rate is commanded
    face_operator_gain_per_s: float = Field(1.5, gt=0)
    return_speed_mps: float = Field(0.5, gt=0, le=1.0)
    return_gain_per_s: float = Field(1.0, gt=0)
    return_arrive_m: float = Field(0.15, gt=0)


def return_velocity(position: tuple[float, float], home: tuple[float, float], speed: float,
                    gain: float) -> tuple[float, float] | None:
    """The world-frame velocity back to ``home`` (a P-controller capped at ``speed``), None once there."""
    ex, ey = home[0] - position[0], home[1] - position[1]
    gap = math.hypot(ex, ey)
    if gap < 1e-9:
        return None
    scale = min(gain, speed / gap)
    return ex * scale, ey * scale


class TelloTracker:
    """Telemetry from the state strings: dead-reckoned x and y, height, yaw in the world, and whether it landed by
    itself. Pure: the vehicle calls it with each state and its arrival time."""

    def __init__(self, config: TelloConfig) -> None:
        self.config = config
        self.power_on_yaw = math.radians(config.power_on_yaw_deg)
        self.x, self.y = config.home_m[0], config.home_m[1]
        self.state: TelloState | None = None
        self.received_ns: int | None = None
        self._grounded_since_ns: int | None = None

    def update(self, state: TelloState, arrival_ns: int) -> None:
        if self.received_ns is not None:
            dt = min(0.5, (arrival_ns - self.received_ns) / 1e9)  # no leap across a gap in the state
            vx, vy = self.world_velocity(state)
            self.x += vx * dt
            self.y += vy * dt
        self.state, self.received_ns = state, arrival_ns
        grounded = state.h <= 0 and state.vgz == 0
        self._grounded_since_ns = (self._grounded_since_ns or arrival_ns) if grounded else None

    def grounded_for_s(self, now_ns: int) -> float:
        return 0.0 if self._grounded_since_ns is None else (now_ns - self._grounded_since_ns) / 1e9

    def world_velocity(self, state: TelloState) -> tuple[float, float]:
        return body_to_world(state.vgx / 10, -state.vgy / 10, self.power_on_yaw)

    @property
    def yaw(self) -> float:
        return wrap_angle(self.power_on_yaw - math.radians(self.state.yaw if self.state else 0))

    def vehicle_state(self, flight: FlightState, now_s: float) -> VehicleState:
        s = self.state
        home = self.config.home_m
        vx, vy = self.world_velocity(s) if s else (0.0, 0.0)
        return VehicleState(flight_state=flight, position_m=(self.x, self.y, home[2] + (s.h / 100 if s else 0.0)),
                            velocity_mps=(vx, vy, -(s.vgz / 10) if s else 0.0), yaw_rad=self.yaw,
                            battery_pct=float(min(100, max(0, s.bat))) if s else 0.0, home_m=home, time_s=now_s,
                            state_age_s=max(0.0, now_s - self.received_ns / 1e9) if self.received_ns else 0.0)


class TelloVehicle:
    """The Vehicle and LateOutcomes of a Tello; see the module docstring."""

    def __init__(self, config: TelloConfig) -> None:
        self.config = c = config
        self.tracker = TelloTracker(config)
        self.flight = FlightState.LANDED
        self.link = TelloLink(c.host, c.command_port, c.bind, c.state_port, reply_timeout_s=c.reply_timeout_s,
                              keepalive_s=c.keepalive_s, max_rate_hz=c.max_commands_per_s, rc_hz=c.rc_hz,
                              on_state=self._on_state)
        self.video = TelloVideo(c.bind, c.video_port)
        self._lock = threading.RLock()
        self._outcomes: list[ActionOutcome] = []
        self._late: dict[Pending, Action] = {}
        self._setpoint = BodyVelocity()
        self._garbled: set[str] = set()
        self._connected = False
        self._state_lost = False
        self._face_rc = ""

    # ------------------------------------------------------------------ lifecycle
    @property
    def camera(self) -> TelloVideo:
        return self.video

    def connect(self) -> None:
        self.video.start()
        self.link.start()
        self.link.request("command")  # SDK mode: the Tello starts sending its state
        self.link.request("streamon")
        self._connected = True
        log.info("Tello at %s:%d; state on port %d, video on port %d", *self.link.target, self.config.state_port,
                 self.config.video_port)

    @property
    def is_connected(self) -> bool:
        received = self.tracker.received_ns
        return self._connected and received is not None and not self._state_lost

    def close(self) -> None:
        if self._connected:
            self._connected = False
            self.link.close()
            self.video.close()

    # ------------------------------------------------------------------ state
    def _on_state(self, data: bytes, arrival_ns: int) -> None:
        try:
            state = parse_state(data)
        except GarbledState as exc:
            # The first word names the kind (a field, "missing", "not", "field"): two words would take a field
            # name from the datagram itself ("field 'x7' has no ':'"), and random garbage would log every datagram.
            kind = str(exc).split(" ", 1)[0]
            if kind not in self._garbled:
                self._garbled.add(kind)
                log.warning("garbled Tello state ignored (said once for this kind): %s", exc)
            return
        with self._lock:
            self.tracker.update(state, arrival_ns)
            if self.flight in (FlightState.FLYING, FlightState.RETURNING, FlightState.LANDING) and \
                    self.tracker.grounded_for_s(arrival_ns) > 1.0:
                if self.flight is not FlightState.LANDING:
                    log.warning("the Tello is on the ground by itself (auto-land, low battery or a crash)")
                self._landed()

    def state(self) -> VehicleState:
        with self._lock:
            return self.tracker.vehicle_state(self.flight, time.monotonic())

    def _battery_low(self) -> bool:
        s = self.tracker.state
        return s is not None and s.bat <= self.config.takeoff_min_battery_pct

    def _landed(self) -> None:
        self.flight = FlightState.LANDED
        self._setpoint = BodyVelocity()
        self.link.clear_rc()

    # ------------------------------------------------------------------ actions
    def takeoff(self) -> ActionResult:
        with self._lock:
            if not self.is_connected:
                return ActionResult.NOT_CONNECTED
            if self.flight is not FlightState.LANDED:
                return ActionResult.DENIED_NOT_LANDED
            if self._battery_low():
                return ActionResult.DENIED_BATTERY
            self.flight = FlightState.TAKING_OFF
        return self._manoeuvre(Action.TAKEOFF, "takeoff")

    def land(self) -> ActionResult:
        with self._lock:
            if self.flight is FlightState.LANDED:
                return ActionResult.DENIED_LANDED
            if self.flight is FlightState.LANDING:  # a second land would be answered "error Motor stop" once down
                return ActionResult.ACCEPTED
            self.flight = FlightState.LANDING
            self._setpoint = BodyVelocity()
            self.link.clear_rc()
        return self._manoeuvre(Action.LAND, "land")

    def emergency(self) -> ActionResult:
        """Stops the motors at once, wherever the Tello is (it falls): for the safety path only."""
        self.link.send_now("emergency")
        with self._lock:
            self._landed()
        return ActionResult.ACCEPTED

    def _manoeuvre(self, action: Action, command: str) -> ActionResult:
        pending = self.link.request(command, self.config.manoeuvre_timeout_s, self._answered)
        reply = pending.wait(self.config.action_wait_s)
        with self._lock:
            if reply is None and pending.reply is None:
                self._late[pending] = action
                return ActionResult.ACCEPTED
            reply = pending.reply
            assert reply is not None
            result = action_result(reply, battery_low=self._battery_low())
            if not result.accepted:
                log.warning("%s answered %r", command, reply.text)  # the typed result cannot carry the words
            return result

    def _answered(self, pending: Pending) -> None:
        """The reply to takeoff or land (or its time-out): the flight state, and an outcome if the call returned."""
        reply = pending.reply
        assert reply is not None
        with self._lock:
            height = self.tracker.state.h if self.tracker.state else 0
            if pending.command == "takeoff" and self.flight is FlightState.TAKING_OFF:
                airborne = reply.ok or (reply.kind is ReplyKind.TIMEOUT and height > 30)
                self.flight = FlightState.FLYING if airborne else FlightState.LANDED
            elif pending.command == "land" and self.flight is FlightState.LANDING:
                if reply.ok or height <= 0:
                    self._landed()
                else:
                    self.flight = FlightState.FLYING
            action = self._late.pop(pending, None)
            if action is not None:
                result = action_result(reply, battery_low=self._battery_low())
                self._outcomes.append(ActionOutcome(action=action, result=result, reason=reply.text))
                if not result.accepted:
                    log.warning("%s answered %r", pending.command, reply.text)

    def outcomes(self) -> list[ActionOutcome]:
        with self._lock:
            done, self._outcomes = self._outcomes, []
            return done

    def hover(self) -> ActionResult:
        with self._lock:
            match self.flight:
                case FlightState.LANDED:
                    return ActionResult.DENIED_LANDED
                case FlightState.TAKING_OFF | FlightState.LANDING:
                    return ActionResult.DENIED_STATE
            self.flight = FlightState.FLYING  # hover ends a return home too
            self._send_rc(BodyVelocity())
            return ActionResult.ACCEPTED

    def return_home(self) -> ActionResult:
        with self._lock:
            match self.flight:
                case FlightState.LANDED:
                    return ActionResult.DENIED_LANDED
                case FlightState.FLYING | FlightState.RETURNING:
                    self.flight = FlightState.RETURNING
                    return ActionResult.ACCEPTED
            return ActionResult.DENIED_STATE

    def set_body_velocity(self, setpoint: BodyVelocity) -> BodyVelocity:
        """Sent as ``rc`` only while flying (never before take-off); returns what the sticks stand for after
        clamping to ±100 and rounding to whole steps."""
        with self._lock:
            if self.flight is not FlightState.FLYING:
                return BodyVelocity()
            return self._send_rc(setpoint)

    def _send_rc(self, setpoint: BodyVelocity) -> BodyVelocity:
        sticks = rc_sticks(setpoint)
        applied = sticks_velocity(sticks)
        self._setpoint = applied
        self.link.set_rc(format_rc(sticks), repeat_as_keepalive=True)
        return applied

    # ------------------------------------------------------------------ the regular work
    def poll(self, now_s: float) -> None:
        with self._lock:
            self._watch_state(time.monotonic_ns())
            if self.flight is FlightState.RETURNING:
                self._fly_home()
            elif self.flight is FlightState.FLYING and self.config.face_operator and self._setpoint.yaw_rate == 0:
                self._face_operator()

    def _watch_state(self, now_ns: int) -> None:
        received = self.tracker.received_ns
        lost = received is not None and (now_ns - received) / 1e9 > self.config.state_loss_s
        if lost and not self._state_lost:
            log.warning("no Tello state for over %.1f s", self.config.state_loss_s)
        elif self._state_lost and not lost:
            log.info("Tello state back")
        self._state_lost = lost

    def _fly_home(self) -> None:
        t, c = self.tracker, self.config
        velocity = return_velocity((t.x, t.y), c.home_m[:2], c.return_speed_mps, c.return_gain_per_s)
        if velocity is None or math.dist((t.x, t.y), c.home_m[:2]) < c.return_arrive_m:
            log.info("home: landing")
            self.link.set_rc(format_rc((0, 0, 0, 0)), repeat_as_keepalive=False)
            self.flight = FlightState.LANDING
            self._late[self.link.request("land", c.manoeuvre_timeout_s, self._answered)] = Action.RETURN_HOME
            return
        forward, left = world_to_body(*velocity, t.yaw)
        self._send_rc(BodyVelocity(forward=forward, left=left))

    def _face_operator(self) -> None:
        t = self.tracker
        error = wrap_angle(yaw_facing_operator((t.x, t.y, 0.0)) - t.yaw)
        limit = math.radians(RC_FULL_SCALE_YAW_DPS)
        rate = max(-limit, min(limit, self.config.face_operator_gain_per_s * error))
        command = format_rc(rc_sticks(self._setpoint.model_copy(update={"yaw_rate": rate})))
        if command != self._face_rc:  # the Tello holds an rc: send only what changed
            self._face_rc = command
            self.link.set_rc(command, repeat_as_keepalive=True)


def create(config: TelloConfig, camera_fps: float) -> TelloVehicle:
    return TelloVehicle(config)


BACKEND = Backend(config=TelloConfig, create=create)
