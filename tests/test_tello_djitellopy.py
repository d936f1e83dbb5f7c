"""djitellopy 2.5.0, the Tello client most people use, against the Tello emulator.

djitellopy binds 0.0.0.0:8889 itself, so it cannot share a network stack with an emulated Tello: as the real drone
is another host, the test puts each in a network namespace of its own, joined by a veth pair (needs root)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.launcher import end_process

ROOT = Path(__file__).resolve().parent.parent
IP = shutil.which("ip") or "/usr/sbin/ip"

CLIENT = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from djitellopy import Tello
    out = {}
    tello = Tello(host=sys.argv[1])
    tello.connect()
    out["battery"] = tello.get_battery()
    out["query_battery"] = tello.query_battery()
    out["sdk"] = tello.query_sdk_version()
    out["temperature"] = tello.get_temperature()
    out["query_temperature"] = tello.query_temperature()
    out["query_barometer"] = tello.query_barometer()
    out["query_speed"] = tello.query_speed()
    out["barometer"] = tello.get_barometer()
    out["yaw0"] = tello.get_yaw()
    tello.streamon()
    reader = tello.get_frame_read()
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and not reader.frame.any():
        time.sleep(0.1)
    out["frame"] = list(reader.frame.shape) if reader.frame.any() else None
    tello.takeoff()
    out["height"] = tello.get_height()
    out["query_height"] = tello.query_height()
    tello.move_forward(50)
    tello.rotate_clockwise(90)
    time.sleep(0.3)
    out["yaw1"] = tello.get_yaw()
    tello.send_rc_control(0, 20, 0, 0)
    time.sleep(0.5)
    out["speed"] = [tello.get_speed_x(), tello.get_speed_y()]
    tello.send_rc_control(0, 0, 0, 0)
    tello.land()
    time.sleep(0.3)
    out["height_landed"] = tello.get_height()
    out["flight_time"] = tello.get_flight_time()
    reader.stop()
    print("RESULT " + json.dumps(out), flush=True)
""")


# The emulator on the Tello's own ports, as `skyhand emulate tello --bind 0.0.0.0` runs it.
EMULATOR = textwrap.dedent("""
    import threading
    from services.emulators.tello import TelloEmulator, TelloEmulatorSettings, make_world
    from services.emulators.world import WorldSettings
    world = make_world(WorldSettings(imagery="landmark-templates", fps=5), None)
    world.start()
    emulator = TelloEmulator(world, TelloEmulatorSettings(bind="0.0.0.0"))
    emulator.start()
    threading.Event().wait()
""")


def ip(*args: str) -> None:
    subprocess.run([IP, *args], check=True, capture_output=True, timeout=10)


@pytest.fixture()
def two_hosts() -> Iterator[tuple[str, str, str]]:
    """(client namespace, drone namespace, the drone's address) joined by a veth pair; removed at the end."""
    pytest.importorskip("djitellopy", reason="djitellopy is not installed")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    tag = os.getpid() % 100000
    client, drone = f"skyhand-tc-{tag}", f"skyhand-td-{tag}"
    subnet = f"10.214.{tag % 250}"
    made = []
    try:
        for ns in (client, drone):
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        ip("link", "add", f"stc{tag}", "type", "veth", "peer", "name", f"std{tag}")
        ip("link", "set", f"stc{tag}", "netns", client)
        ip("link", "set", f"std{tag}", "netns", drone)
        for ns, dev, host in ((client, f"stc{tag}", 1), (drone, f"std{tag}", 2)):
            ip("-n", ns, "addr", "add", f"{subnet}.{host}/24", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
    except (subprocess.CalledProcessError, FileNotFoundError) as exc:
        for ns in made:
            subprocess.run([IP, "netns", "del", ns], capture_output=True, timeout=10)
        pytest.skip(f"cannot make network namespaces here: {exc}")
    try:
        yield client, drone, f"{subnet}.2"
    finally:
        for ns in made:
            subprocess.run([IP, "netns", "del", ns], capture_output=True, timeout=10)


def test_djitellopy_connects_streams_reads_state_flies_and_lands_against_the_emulator(two_hosts, tmp_path):
    client, drone, address = two_hosts
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    log = (tmp_path / "emulator.log").open("w")
    emulator = subprocess.Popen([IP, "netns", "exec", drone, sys.executable, "-c", EMULATOR],
                                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        run = subprocess.run([IP, "netns", "exec", client, sys.executable, "-c", CLIENT, address], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=90)
    finally:
        end_process(emulator, 10.0)
        log.close()
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    assert lines, f"djitellopy failed:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}\n" \
                  f"emulator:\n{(tmp_path / 'emulator.log').read_text()[-2000:]}"
    out = json.loads(lines[0][len("RESULT "):])
    assert 90 <= out["battery"] <= 100 and abs(int(out["query_battery"]) - out["battery"]) <= 1
    assert out["sdk"] == "20" and out["temperature"] > 0 and out["barometer"] > 0 and out["query_barometer"] > 0
    assert out["query_temperature"] > 0 and out["query_speed"] == 100
    assert out["frame"] is not None and out["frame"][2] == 3 and out["frame"][0] >= 240
    assert out["height"] >= 80 and abs(out["query_height"] - out["height"]) <= 10
    assert out["yaw0"] == 0 and 85 <= out["yaw1"] <= 95  # clockwise is positive
    # after cw 90, forward is the power-on frame's right (+y): the state's velocity is in that frame
    assert out["speed"][0] == 0 and out["speed"][1] > 0 and out["height_landed"] == 0 and out["flight_time"] > 3
