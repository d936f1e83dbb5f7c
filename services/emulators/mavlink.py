"""``skyhand emulate mavlink --autopilot px4|ardupilot``: an ArduCopter or PX4 multicopter over MAVLink, as its SITL
serves it, flying the simulator.

Ports as the SITLs use them, each movable by a flag:

* PX4 (``make px4_sitl``) sends to udp 14540 (an offboard API: MAVSDK, MAVROS, Skyhand's backend) and udp 14550 (a
  ground station) from ports of its own, and listens for the replies where it sends from;
* ArduPilot (``sim_vehicle.py``) serves tcp 5760, and MAVProxy's usual output is udp 14550;
* with ``--video-port``, the simulated camera as H.264 over udp to that port (off by default), as Gazebo's camera
  plugin sends it to udp 5600 for a SITL; a backend takes it as ``camera: h264-udp://HOST:PORT``.

Naming any udp port (``--udp``, ``--api-port``, ``--gcs-port``) replaces the default ones and turns the default tcp
port off, so that emulators started side by side on free ports share none.

The autopilot's rules are :mod:`services.emulators.mavlink_autopilot`'s, its messages
:mod:`services.emulators.mavlink_wire`'s. The world flies with ``face_operator=False`` and no setpoint time-out of
its own: an autopilot holds its heading, and the GUIDED / offboard time-outs are the autopilot's.
"""

from __future__ import annotations

import argparse
import logging
import socket
import threading
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field
from pymavlink.dialects.v20 import ardupilotmega as mav

from services.drone_agent.mavlink.modes import Autopilot
from services.emulators.h264_sender import H264Sender
from services.emulators.mavlink_autopilot import AutopilotConfig, EmulatedAutopilot
from services.emulators.mavlink_wire import AutopilotWire
from services.emulators.world import EmulatedWorld, WorldSettings

log = logging.getLogger("skyhand.emulator.mavlink")

DEFAULT_UDP = {Autopilot.PX4: [14540, 14550], Autopilot.ARDUPILOT: [14550]}
DEFAULT_TCP = {Autopilot.PX4: None, Autopilot.ARDUPILOT: 5760}


class EmulatorConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    autopilot: AutopilotConfig = Field(default_factory=AutopilotConfig)
    bind: str = "127.0.0.1"
    target: str = ""  # where the udp ports are; empty: the bind address (127.0.0.1 when binding every address)
    udp_ports: list[int] = Field(default_factory=list)
    tcp_port: int | None = None
    telemetry_hz: int = Field(10, gt=0, le=50)
    video_port: int | None = Field(None, ge=1, le=65535)  # H.264 of the simulated camera to this udp port
    video_host: str = ""  # where the video goes; empty: the udp target
    video_bitrate: int = Field(1_500_000, gt=0)


class Link:
    """One connection to a client: its own sequence numbers and parser, and a way to send bytes."""

    def __init__(self, name: str, write: Callable[[bytes], None]) -> None:
        self.name = name
        self._write = write
        self._lock = threading.Lock()
        self._out = mav.MAVLink(self, srcSystem=1, srcComponent=1)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.closed = False

    def write(self, buf: bytes) -> None:  # the MAVLink object's file
        self._write(buf)

    def send(self, messages: list[Any]) -> None:
        with self._lock:
            for msg in messages:
                try:
                    self._out.send(msg)
                except OSError as exc:
                    if not self.closed:
                        log.info("%s: %s", self.name, exc)
                    self.closed = True
                    return

    def send_raw(self, data: bytes) -> None:
        with self._lock:
            self._write(data)


class MavlinkEmulator:
    """The emulator in-process: ``start()`` binds and runs its threads, ``close()`` stops them. The world is the
    caller's to start and close."""

    def __init__(self, world: EmulatedWorld, config: EmulatorConfig) -> None:
        self.world = world
        self.config = config
        kind = config.autopilot.autopilot
        self.udp_ports = config.udp_ports or DEFAULT_UDP[kind]
        self.tcp_port = config.tcp_port if config.udp_ports or config.tcp_port is not None else DEFAULT_TCP[kind]
        self.autopilot = EmulatedAutopilot(world.vehicle, config.autopilot)
        self.wire = AutopilotWire(self.autopilot, lambda: world.telemetry_lost)
        self._links: list[Link] = []
        self._links_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sockets: list[socket.socket] = []
        self.tcp_address: tuple[str, int] | None = None
        self.video: H264Sender | None = None
        # For tests: commands it takes without a COMMAND_ACK, and a switch that silences its telemetry (a link lost).
        self.unanswered_commands: set[int] = set()
        self.muted = threading.Event()

    def start(self) -> None:
        target = self.config.target or ("127.0.0.1" if self.config.bind in ("0.0.0.0", "") else self.config.bind)
        for port in self.udp_ports:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind((self.config.bind, 0))
            sock.settimeout(0.2)
            self._sockets.append(sock)
            link = Link(f"udp {target}:{port}", _sender(sock, (target, port)))
            self._add(link)
            self._spawn(f"mavlink-udp-{port}", self._read_udp, sock, link)
        if self.tcp_port is not None:
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            server.bind((self.config.bind, self.tcp_port))
            server.listen(4)
            server.settimeout(0.2)
            self.tcp_address = server.getsockname()
            self._sockets.append(server)
            self._spawn("mavlink-tcp", self._accept, server)
        self._spawn("mavlink-telemetry", self._telemetry)
        video = self._start_video(target)
        log.info("%s emulator: udp to %s, tcp %s, video %s", self.config.autopilot.autopilot.value,
                 ", ".join(f"{target}:{p}" for p in self.udp_ports), self.tcp_address or "off", video or "off")

    def _start_video(self, udp_target: str) -> str:
        """The camera's H.264 to the video port, from a socket of its own; where it goes ("" when off)."""
        if self.config.video_port is None:
            return ""
        host = self.config.video_host or udp_target
        sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind((self.config.bind if ":" not in host else "::", 0))
        self._sockets.append(sock)
        self.video = H264Sender(self.world, sock, self.config.video_bitrate, (host, self.config.video_port))
        self.video.start()
        self.video.stream(True)
        return f"h264 to {host}:{self.config.video_port}"

    def close(self) -> None:
        self._stop.set()
        if self.video is not None:
            self.video.close()
        for sock in self._sockets:
            sock.close()
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()

    def send_raw(self, data: bytes) -> None:
        """Bytes as they are to every client (a test's garbled or unknown message)."""
        for link in self._current_links():
            link.send_raw(data)

    # ------------------------------------------------------------------ threads
    def _spawn(self, name: str, target: Callable[..., None], *args: Any) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _add(self, link: Link) -> None:
        with self._links_lock:
            self._links.append(link)

    def _current_links(self) -> list[Link]:
        with self._links_lock:
            self._links = [link for link in self._links if not link.closed or link.name.startswith("udp")]
            return list(self._links)

    def _receive(self, link: Link, data: bytes) -> None:
        for msg in link.parser.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA" or self.muted.is_set():
                continue
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT") and msg.command in self.unanswered_commands:
                continue
            try:
                replies = self.wire.answer(msg)
            except Exception:  # a client's odd message must not stop the autopilot
                log.exception("answering %s", msg.get_type())
                continue
            if replies:
                link.send(replies)

    def _read_udp(self, sock: socket.socket, link: Link) -> None:
        while not self._stop.is_set():
            try:
                data, _ = sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return  # the socket was closed, or the client's port is not open yet (ICMP on Linux)
            self._receive(link, data)

    def _accept(self, server: socket.socket) -> None:
        while not self._stop.is_set():
            try:
                conn, peer = server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(0.2)
            self._sockets.append(conn)
            link = Link(f"tcp {peer[0]}:{peer[1]}", conn.sendall)
            self._add(link)
            self._spawn(f"mavlink-tcp-{peer[1]}", self._read_tcp, conn, link)

    def _read_tcp(self, conn: socket.socket, link: Link) -> None:
        while not self._stop.is_set() and not link.closed:
            try:
                data = conn.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                break
            if not data:
                break
            self._receive(link, data)
        link.closed = True

    def _telemetry(self) -> None:
        rate = self.config.telemetry_hz
        tick = 0
        while not self._stop.wait(1.0 / rate):
            self.autopilot.tick()
            messages = self.wire.telemetry(tick, rate)
            if self.muted.is_set():
                continue
            for link in self._current_links():
                link.send(messages)
            tick += 1


def _sender(sock: socket.socket, address: tuple[str, int]) -> Callable[[bytes], None]:
    def send(buf: bytes) -> None:
        sock.sendto(buf, address)
    return send


# ---------------------------------------------------------------------- skyhand emulate mavlink
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--autopilot", choices=[a.value for a in Autopilot], default="px4",
                        help="which autopilot to be (default px4)")
    parser.add_argument("--udp", type=int, action="append", metavar="PORT",
                        help="a udp port to send to and answer from (repeatable; default px4 14540 and 14550, "
                             "ardupilot 14550)")
    parser.add_argument("--api-port", type=int, metavar="PORT",
                        help="the offboard API's udp port (PX4's 14540), as one more --udp")
    parser.add_argument("--gcs-port", type=int, metavar="PORT",
                        help="the ground station's udp port (14550), as one more --udp")
    parser.add_argument("--target", default="", metavar="ADDRESS",
                        help="the host of the udp ports (default the --bind address, 127.0.0.1 for 0.0.0.0)")
    parser.add_argument("--tcp", type=int, metavar="PORT",
                        help="serve MAVLink on this tcp port (default ardupilot 5760 unless a udp port is named, "
                             "px4 none; 0 for any port)")
    parser.add_argument("--video-port", type=int, metavar="PORT",
                        help="send the camera as H.264 over udp to this port (off unless given; Gazebo's is 5600)")
    parser.add_argument("--video-host", default="", metavar="ADDRESS",
                        help="the host of the video port (default the host of the udp ports)")
    parser.add_argument("--ready-after", type=float, default=3.0, metavar="S",
                        help="seconds before the estimator is ready and arming is allowed (default 3)")
    parser.add_argument("--offboard-loss", choices=["land", "hold"], default="land",
                        help="PX4's action when offboard setpoints stop (COM_OBL_ACT; default land)")


def config_from(args: argparse.Namespace) -> EmulatorConfig:
    autopilot = AutopilotConfig(autopilot=Autopilot(args.autopilot), ready_after_s=args.ready_after,
                                offboard_loss_action=args.offboard_loss)
    named = [*(args.udp or []), *(p for p in (args.api_port, args.gcs_port) if p is not None)]
    udp_ports = list(dict.fromkeys(named))  # in order, each once
    tcp = args.tcp if args.tcp is not None else (None if udp_ports else DEFAULT_TCP[autopilot.autopilot])
    return EmulatorConfig(autopilot=autopilot, bind=args.bind, target=args.target, udp_ports=udp_ports, tcp_port=tcp,
                          video_port=args.video_port, video_host=args.video_host)


def make_world(settings: WorldSettings, args: argparse.Namespace | None = None) -> EmulatedWorld:
    return EmulatedWorld(settings, face_operator=False, setpoint_timeout_s=None)


def serve(args: argparse.Namespace, world: EmulatedWorld, stop: threading.Event) -> None:
    emulator = MavlinkEmulator(world, config_from(args))
    emulator.start()
    try:
        stop.wait()
    finally:
        emulator.close()
