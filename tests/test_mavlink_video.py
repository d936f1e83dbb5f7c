"""The MAVLink emulator's camera as H.264 over udp (as Gazebo sends a SITL's to udp 5600) and the backend's
``camera: h264-udp://HOST:PORT``: images arrive decoded, newest only, with the capture time the emulator wrote in
the SEI. And the flags and settings a demo starts the emulator and the agent with, run as commands."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest
from mavlink_rig import emulator, free_udp_port
from pydantic import ValidationError
from waiting import wait_until

from services.drone_agent.h264_udp import H264UdpCamera, parse_h264_udp
from services.drone_agent.mavlink.backend import MavlinkConfig, MavlinkVehicle, camera_of, create
from services.drone_agent.mavlink.camera import LocalCamera
from services.drone_agent.mavlink.modes import Autopilot
from services.drone_agent.vehicle import CameraImage, FlightState
from services.launcher import end_process

ROOT = Path(__file__).resolve().parent.parent


@contextmanager
def connected(config: MavlinkConfig) -> Iterator[MavlinkVehicle]:
    vehicle = create(config, 10.0)
    vehicle.connect()
    try:
        yield vehicle
    finally:
        vehicle.close()


def first_image(vehicle: MavlinkVehicle, timeout_s: float) -> CameraImage:
    got: list[CameraImage] = []

    def arrived() -> bool:
        image = vehicle.camera.read()
        if image is not None:
            got.append(image)
        return bool(got)

    assert wait_until(arrived, timeout_s), f"no image from the H.264 stream within {timeout_s} s"
    return got[0]


def test_the_backend_decodes_the_emulators_h264_with_the_capture_time_of_the_sei():
    video = free_udp_port()
    with emulator(Autopilot.PX4, video_port=video, fps=10.0) as emu:
        taken: set[int] = set()
        wait_image = emu.world.wait_image

        def recording(after_seq: int, timeout_s: float):  # the sender's images, as they are handed to it
            got = wait_image(after_seq, timeout_s)
            if got is not None:
                taken.add(got[1].capture_ns)
            return got

        emu.world.wait_image = recording  # type: ignore[method-assign]
        config = MavlinkConfig(endpoint=f"udpin:127.0.0.1:{emu.udp_ports[0]}", camera=f"h264-udp://127.0.0.1:{video}",
                               home_m=emu.world.vehicle.state().home_m)
        with connected(config) as vehicle:
            assert isinstance(vehicle.camera, H264UdpCamera) and vehicle.is_connected
            image = first_image(vehicle, 5.0)
            assert image.bgr.shape == (720, 1280, 3)
            assert image.capture_ns in taken  # the emulator's capture time, not the arrival
            assert 0 < time.time_ns() - image.capture_ns < 1_000_000_000
            time.sleep(0.6)  # six frames or so: only the newest is given, once
            newest = vehicle.camera.read()
            assert newest is not None and newest.capture_ns > image.capture_ns
            assert vehicle.camera.read() is None
            assert vehicle.camera.decoder.dropped >= 2 and vehicle.camera.decoder.errors == 0
            assert (time.time_ns() - newest.capture_ns) / 1e9 < 0.5
        assert emu.video is not None and emu.video.frames_sent >= 5


def test_a_camera_setting_names_its_source():
    assert parse_h264_udp("h264-udp://127.0.0.1:5600") == ("127.0.0.1", 5600)
    assert parse_h264_udp("h264-udp://[::1]:5600") == ("::1", 5600)
    assert parse_h264_udp("flight.mp4") is None
    for wrong in ("h264-udp://127.0.0.1", "h264-udp://:5600", "h264-udp://127.0.0.1:99999"):
        with pytest.raises(ValidationError):
            MavlinkConfig(camera=wrong)
    stream = camera_of(MavlinkConfig(camera="h264-udp://127.0.0.1:5600", camera_hfov_deg=80.0), 10.0)
    assert isinstance(stream, H264UdpCamera) and (stream.bind, stream.port, stream.hfov_deg) == ("127.0.0.1", 5600,
                                                                                              80.0)
    assert isinstance(camera_of(MavlinkConfig(camera="flight.mp4"), 10.0), LocalCamera)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_demos_flags_and_settings_fly_the_emulator_as_a_command(autopilot):
    """``skyhand emulate mavlink`` with the ports a demo gives it, and the agent's --set settings for them."""
    from services.cli import parser, service_settings
    from services.drone_agent.sim.scenario import load_scenario

    udp, video = free_udp_port(), free_udp_port()
    home = list(load_scenario("short-hop").home_m)
    command = [sys.executable, "-m", "services.emulators.cli", "mavlink", "--autopilot", autopilot, "--udp", str(udp),
               "--video-port", str(video), "--scenario", "short-hop", "--imagery", "landmark-templates",
               "--fps", "10", "--ready-after", "0"]
    args = parser().parse_args(["run", "drone-agent", "--set", "vehicle=mavlink",
                                "--set", f"mavlink.endpoint=udpin:127.0.0.1:{udp}",
                                "--set", f"mavlink.camera=h264-udp://127.0.0.1:{video}",
                                "--set", f"mavlink.home_m={home}"])
    config = service_settings(args, {}).backend_config  # type: ignore[attr-defined]
    assert isinstance(config, MavlinkConfig) and config.home_m == tuple(home)
    process = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output: list[str] = []
    reader = threading.Thread(target=lambda: output.extend(process.stdout or []), daemon=True)
    reader.start()
    try:
        config = config.model_copy(update={"connect_timeout_s": 10.0})
        with connected(config) as vehicle:
            assert vehicle.is_connected, "".join(output)
            assert vehicle.view.autopilot is Autopilot(autopilot)
            state = vehicle.state()
            assert state.flight_state is FlightState.LANDED
            assert max(abs(a - b) for a, b in zip(state.position_m, home, strict=True)) < 0.05
            first_image(vehicle, 10.0)
        assert process.poll() is None, "".join(output)
    finally:
        end_process(process, 5.0)
        reader.join(2.0)
    assert "tcp off" in "".join(output)  # a named udp port turns ArduPilot's default tcp 5760 off


def write_video(path: Path, frames: int, fps: float = 20.0) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (160, 120))
    assert writer.isOpened()
    for i in range(frames):
        writer.write(np.full((120, 160, 3), 40 + 40 * i, np.uint8))  # a grey level per frame: which frame it is
    writer.release()


def test_a_companion_camera_plays_a_video_file_newest_first_and_loops(tmp_path):
    """The companion's local camera (``camera: FILE``): images at the file's own rate, each read once, started over
    at the end with ``camera_loop``, and ended without it."""
    video = tmp_path / "operator.avi"
    write_video(video, frames=4)
    camera = camera_of(MavlinkConfig(camera=str(video)), 10.0)
    assert isinstance(camera, LocalCamera)
    camera.start()
    try:
        levels: list[int] = []

        def read_one() -> bool:
            if camera.wait_new(0.2):
                image = camera.read()
                if image is not None:
                    assert image.bgr.shape == (120, 160, 3) and abs(time.time_ns() - image.capture_ns) < 1e9
                    levels.append(round(float(image.bgr.mean()) / 40) - 1)
            return len(levels) >= 10

        assert wait_until(read_one, 5.0, step_s=0.0), levels
        assert camera.read() is None  # each image once
        assert set(levels) <= {0, 1, 2, 3} and levels.count(0) >= 2, levels  # the file started over
    finally:
        camera.close()
    once = LocalCamera(str(video), fps=10.0, hfov_deg=62.2, loop=False)
    once.start()
    try:
        assert once.ended.wait(3.0)
    finally:
        once.close()
