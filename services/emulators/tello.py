"""A DJI Tello on loopback (``skyhand emulate tello``): SDK 2.0 text commands, the state string and H.264 video over
UDP, flying the simulator's vehicle in real time.

As a Tello: commands on the command port (8889) answered to the sender with ``ok``/``error …``/a value; the state
string at 10 Hz to the sender's address at the state port (8890); after ``streamon``, H.264 (libx264, a keyframe
about every second, datagrams of at most 1460 bytes) to the sender's video port (11111). Moves (``forward 50``,
``cw 90``) are answered once flown; ``takeoff`` once climbed; ``rc`` is never answered; with no command for 15 s a
flying Tello lands itself. Units and signs of the state string: :mod:`services.drone_agent.tello.protocol`.
"""

from __future__ import annotations

import argparse
import logging
import math
import socket
import threading
import time

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.sim.physics import wrap_angle
from services.drone_agent.tello.protocol import TelloState, format_state, parse_rc, sticks_velocity
from services.drone_agent.vehicle import ActionResult, BodyVelocity, FlightState, world_to_body
from services.emulators.h264_sender import H264Sender
from services.emulators.world import EmulatedWorld, WorldSettings

log = logging.getLogger("skyhand.emulator.tello")

MOVES = {"forward": (1.0, 0.0, 0.0), "back": (-1.0, 0.0, 0.0), "left": (0.0, 1.0, 0.0), "right": (0.0, -1.0, 0.0),
         "up": (0.0, 0.0, 1.0), "down": (0.0, 0.0, -1.0)}
READS = ("battery?", "speed?", "time?", "height?", "temp?", "attitude?", "baro?", "tof?", "wifi?", "sdk?", "sn?")


class TelloEmulatorSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    bind: str = "127.0.0.1"
    command_port: int = Field(8889, ge=0, le=65535)  # 0: any free port (tests read it back)
    state_port: int = Field(8890, gt=0, le=65535)
    video_port: int = Field(11111, gt=0, le=65535)
    state_hz: float = Field(10.0, gt=0)
    auto_land_s: float = Field(15.0, gt=0)
    video_bitrate: int = Field(1_500_000, gt=0)
    serial: str = "0TQZSKYHAND001"


def tello_state(world: EmulatedWorld, power_on_yaw: float, motor_s: float) -> TelloState:
    """The world's vehicle as the Tello's state string reports it."""
    s = world.vehicle.state()
    forward, left = world_to_body(s.velocity_mps[0], s.velocity_mps[1], power_on_yaw)
    height_cm = round(max(0.0, s.position_m[2] - s.home_m[2]) * 100)
    yaw_deg = round(-math.degrees(wrap_angle(s.yaw_rad - power_on_yaw)))
    return TelloState(yaw=yaw_deg, vgx=round(forward * 10), vgy=round(-left * 10), vgz=round(-s.velocity_mps[2] * 10),
                      templ=58, temph=61, tof=height_cm + 10, h=height_cm, bat=int(s.battery_pct),
                      baro=round(100.0 + s.position_m[2], 2), time=int(motor_s), agz=-1000.0)


class TelloEmulator:
    """The emulated Tello's sockets and threads; ``start()`` binds, ``close()`` lets go (tests run it in-process)."""

    def __init__(self, world: EmulatedWorld, settings: TelloEmulatorSettings | None = None) -> None:
        self.world = world
        self.settings = s = settings or TelloEmulatorSettings()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((s.bind, s.command_port))
        self.sock.settimeout(0.2)
        self.command_port: int = self.sock.getsockname()[1]
        self.video = H264Sender(world, self.sock, s.video_bitrate)
        self.received: list[str] = []  # every command, in order (tests check what was never sent)
        self.received_at: list[float] = []
        self.client: str | None = None
        self.speed_cmps = 100.0
        self._power_on_yaw = world.vehicle.state().yaw_rad
        self._last_command = time.monotonic()
        self._motor_s = 0.0
        self._busy = False
        self._stop = threading.Event()
        self._work: list[tuple[str, tuple[str, int]]] = []
        self._work_ready = threading.Condition()
        self._threads = [threading.Thread(target=f, name=f"tello-emulator-{n}", daemon=True)
                         for n, f in (("commands", self._receive), ("state", self._report), ("work", self._execute))]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()
        self.video.start()
        log.info("Tello emulator: commands on %s:%d, state and video to the sender's ports %d and %d",
                 self.settings.bind, self.command_port, self.settings.state_port, self.settings.video_port)

    def close(self) -> None:
        self._stop.set()
        with self._work_ready:
            self._work_ready.notify_all()
        self.video.close()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self.sock.close()

    # ------------------------------------------------------------------ the command port
    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data, sender = self.sock.recvfrom(1024)
            except TimeoutError:
                continue
            except OSError:
                return
            command = data.decode("utf-8", errors="replace").strip()
            self.received.append(command)
            self.received_at.append(time.monotonic())
            self._last_command = time.monotonic()
            self.client = sender[0]
            self.video.target = (sender[0], self.settings.video_port)
            reply = self._instant(command, sender)
            if reply is not None:
                self._reply(reply, sender)

    def _reply(self, text: str, to: tuple[str, int]) -> None:
        try:
            self.sock.sendto(text.encode(), to)
        except OSError as exc:
            log.debug("reply not sent: %s", exc)

    def _instant(self, command: str, sender: tuple[str, int]) -> str | None:
        """Answers what a Tello answers at once (None: no answer, or the worker answers once the manoeuvre ends)."""
        sticks = parse_rc(command)
        if sticks is not None:
            if self.world.vehicle.state().flight_state is FlightState.FLYING:
                self.world.vehicle.set_body_velocity(sticks_velocity(sticks))
            return None  # a Tello never answers rc
        word = command.split(" ", 1)[0]
        if command in READS:
            return self._read(command)
        match word:
            case "command" | "keepalive":
                return "ok"
            case "emergency":
                self.world.vehicle.land()  # the simulator has no free fall: it comes down at its landing speed
                return "ok"
            case "streamon" | "streamoff":
                self.video.stream(word == "streamon")
                return "ok"
            case "speed":
                return self._set_speed(command)
        if word in ("takeoff", "land", "stop", "cw", "ccw", *MOVES):
            with self._work_ready:
                self._work.append((command, sender))
                self._work_ready.notify()
            return None
        return f"unknown command: {command}"

    def _set_speed(self, command: str) -> str:
        try:
            speed = float(command.split()[1])
        except (IndexError, ValueError):
            return "error"
        if not 10 <= speed <= 100:
            return "error"
        self.speed_cmps = speed
        return "ok"

    def _read(self, command: str) -> str:
        t = tello_state(self.world, self._power_on_yaw, self._motor_s)
        # Plain integers where the SDK 2.0 document and djitellopy read one (height in cm, baro in whole metres).
        return {"battery?": f"{t.bat}", "speed?": f"{round(self.speed_cmps)}", "time?": f"{t.time}",
                "height?": f"{t.h}", "temp?": f"{(t.templ + t.temph) // 2}",
                "attitude?": f"pitch:{t.pitch};roll:{t.roll};yaw:{t.yaw};", "baro?": f"{round(t.baro)}",
                "tof?": f"{t.tof * 10}mm", "wifi?": "90", "sdk?": "20", "sn?": self.settings.serial}[command]

    # ------------------------------------------------------------------ the manoeuvres, one at a time
    def _execute(self) -> None:
        while not self._stop.is_set():
            with self._work_ready:
                while not self._work and not self._stop.is_set():
                    self._work_ready.wait(0.5)
                if self._stop.is_set():
                    return
                command, sender = self._work.pop(0)
            self._busy = True
            reply = self._fly(command)
            self._last_command, self._busy = time.monotonic(), False  # the 15 s count from the answer
            self._reply(reply, sender)

    def _fly(self, command: str) -> str:
        vehicle = self.world.vehicle
        word, _, argument = command.partition(" ")
        state = vehicle.state().flight_state
        if word == "takeoff":
            result = vehicle.takeoff()
            if result is ActionResult.DENIED_BATTERY:
                return "error"
            if result is not ActionResult.ACCEPTED:
                return "error Not joystick" if state is not FlightState.LANDED else "error"
            return self._await(FlightState.FLYING, 20.0)
        if word == "land":
            if state is FlightState.LANDED:
                return "error Motor stop"
            vehicle.land()
            return self._await(FlightState.LANDED, 20.0)
        if state is FlightState.LANDED:
            return "error Motor stop"
        if word == "stop":
            vehicle.hover()
            return "ok"
        try:
            amount = float(argument)
        except ValueError:
            return "error"
        if word in ("cw", "ccw"):
            return self._turn(math.radians(amount) * (-1 if word == "cw" else 1)) if 1 <= amount <= 360 else "error"
        return self._move(MOVES[word], amount / 100) if 20 <= amount <= 500 else "error"

    def _await(self, wanted: FlightState, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self._stop.is_set():
            if self.world.vehicle.state().flight_state is wanted:
                return "ok"
            time.sleep(0.05)
        return "error"

    def _move(self, body_direction: tuple[float, float, float], distance_m: float) -> str:
        vehicle = self.world.vehicle
        start = vehicle.state()
        dx, dy = (math.cos(start.yaw_rad) * body_direction[0] - math.sin(start.yaw_rad) * body_direction[1],
                  math.sin(start.yaw_rad) * body_direction[0] + math.cos(start.yaw_rad) * body_direction[1])
        target = np.array(start.position_m) + distance_m * np.array([dx, dy, body_direction[2]])
        speed = self.speed_cmps / 100
        deadline = time.monotonic() + distance_m / speed * 2 + 3
        while time.monotonic() < deadline and not self._stop.is_set():
            now = vehicle.state()
            if now.flight_state is not FlightState.FLYING:
                return "error Motor stop"
            remaining = target - np.array(now.position_m)
            gap = float(np.linalg.norm(remaining))
            if gap < 0.05:
                vehicle.hover()
                return "ok"
            velocity = remaining / gap * min(speed, 1.5 * gap)
            forward, left = world_to_body(velocity[0], velocity[1], now.yaw_rad)
            vehicle.set_body_velocity(BodyVelocity(forward=forward, left=left, up=float(velocity[2])))
            time.sleep(0.02)
        vehicle.hover()
        return "error"

    def _turn(self, angle_rad: float) -> str:
        vehicle = self.world.vehicle
        target = vehicle.state().yaw_rad + angle_rad
        deadline = time.monotonic() + abs(angle_rad) / math.radians(60) + 3
        while time.monotonic() < deadline and not self._stop.is_set():
            left = wrap_angle(target - vehicle.state().yaw_rad)
            if abs(left) < math.radians(1):
                vehicle.hover()
                return "ok"
            rate = math.copysign(min(math.radians(90), 3 * abs(left)), left)
            vehicle.set_body_velocity(BodyVelocity(yaw_rate=rate))
            time.sleep(0.02)
        vehicle.hover()
        return "error"

    # ------------------------------------------------------------------ the state port and the auto-land
    def _report(self) -> None:
        period = 1.0 / self.settings.state_hz
        last = time.monotonic()
        while not self._stop.wait(period):
            now = time.monotonic()
            flight = self.world.vehicle.state().flight_state
            if flight is not FlightState.LANDED:
                self._motor_s += now - last
            last = now
            if flight is FlightState.FLYING and not self._busy and now - self._last_command > self.settings.auto_land_s:
                log.warning("no command for %.0f s: landing, as a Tello does", self.settings.auto_land_s)
                self._last_command = now
                self.world.vehicle.land()
            if self.client is None or self.world.telemetry_lost:
                continue
            data = format_state(tello_state(self.world, self._power_on_yaw, self._motor_s))
            try:
                self.sock.sendto(data, (self.client, self.settings.state_port))
            except OSError as exc:
                log.debug("state not sent: %s", exc)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--command-port", type=int, default=8889, help="UDP port for commands (default 8889)")
    parser.add_argument("--state-port", type=int, default=8890,
                        help="the client's UDP port the state string goes to (default 8890)")
    parser.add_argument("--video-port", type=int, default=11111,
                        help="the client's UDP port the H.264 video goes to (default 11111)")
    parser.add_argument("--auto-land", type=float, default=15.0, metavar="SECONDS",
                        help="land after this long without a command, as a Tello does (default 15)")


def make_world(settings: WorldSettings, args: argparse.Namespace) -> EmulatedWorld:
    # A Tello holds an rc setpoint until the next one and does not turn to its operator by itself.
    return EmulatedWorld(settings, face_operator=False, setpoint_timeout_s=None)


def serve(args: argparse.Namespace, world: EmulatedWorld, stop: threading.Event) -> None:
    emulator = TelloEmulator(world, TelloEmulatorSettings(
        bind=args.bind, command_port=args.command_port, state_port=args.state_port, video_port=args.video_port,
        auto_land_s=args.auto_land))
    emulator.start()
    try:
        stop.wait()
    finally:
        emulator.close()
