"""The MAVLink emulator in-process on free 127.0.0.1 ports, for the backend and client tests."""

from __future__ import annotations

import socket
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from services.drone_agent.mavlink.modes import Autopilot
from services.emulators.mavlink import EmulatorConfig, MavlinkEmulator, make_world
from services.emulators.mavlink_autopilot import AutopilotConfig
from services.emulators.world import WorldSettings


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def emulator(autopilot: Autopilot, *, ready_after_s: float = 0.0, battery_pct: float = 100.0, tcp: bool = False,
             video_port: int | None = None, fps: float = 2.0, **changes: Any) -> Iterator[MavlinkEmulator]:
    """An emulator sending to one free udp port (``.udp_ports[0]``) and, with ``tcp``, serving a free tcp port
    (``.tcp_address``); with ``video_port``, its camera as H.264 there. Its world flies the short-hop scenario
    without photos at a small frame rate."""
    world = make_world(WorldSettings(scenario="short-hop", imagery="landmark-templates", fps=fps,
                                     battery_start_pct=battery_pct))
    config = EmulatorConfig(autopilot=AutopilotConfig(autopilot=autopilot, ready_after_s=ready_after_s, **changes),
                            udp_ports=[free_udp_port()], tcp_port=0 if tcp else None, video_port=video_port)
    emu = MavlinkEmulator(world, config)
    world.start()
    emu.start()
    try:
        yield emu
    finally:
        emu.close()
        world.close()


def unknown_message(msg_id: int = 42424) -> bytes:
    """A well-framed MAVLink 2 packet of a message id no dialect knows."""
    payload = b"\x01\x02\x03"
    return bytes([0xFD, len(payload), 0, 0, 7, 1, 1]) + struct.pack("<I", msg_id)[:3] + payload + b"\x00\x00"
