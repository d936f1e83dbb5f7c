"""The key space read with the `zenoh` command-line tool (zenoh-cli) and Skyhand's decoder, as docs/architecture.md
shows it: a router on loopback, a service publishing, the tool subscribing and asking for liveliness."""

import json
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from shared.bus import Bus, QoS
from shared.config import BusSettings
from shared.keys import Service, Topic
from shared.messages import Safety, SafetyLevel

ZENOH = Path(sys.executable).with_name("zenoh")
pytestmark = pytest.mark.skipif(not ZENOH.is_file() and shutil.which("zenoh") is None,
                                reason="zenoh-cli not installed (`make install` installs it)")


def tool(endpoint: str, *args: str) -> list[str]:
    """The command line of docs/architecture.md, pointed at the test's router."""
    return [str(ZENOH if ZENOH.is_file() else shutil.which("zenoh")), "--cfg", 'mode:"client"',
            "--cfg", f'connect/endpoints:["{endpoint}"]', *args]


def forward_lines(process: subprocess.Popen, into: queue.Queue) -> None:
    """The tool's output, line by line, so the test can wait for it with a timeout."""
    assert process.stdout is not None
    for line in process.stdout:
        into.put(line)


def test_subscribe_with_the_skyhand_decoder_prints_messages_as_json(router):
    bus = Bus(BusSettings(connect=[router]), "sky1", Service.SAFETY_MONITOR, "probe")
    sub = subprocess.Popen(tool(router, "subscribe", "-k", "skyhand/v1/sky1/**", "--decoder", "skyhand",
                                "--line", "{key} {value}"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=forward_lines, args=(sub, lines), daemon=True).start()
    publisher = bus.publisher(Topic.SAFETY, QoS.COMMAND)
    try:
        deadline = time.monotonic() + 20.0  # the tool needs a moment to connect and declare its subscriber
        seen = None
        seq = 0
        while seen is None and time.monotonic() < deadline:
            publisher.put(Safety(drone="sky1", seq=seq, stamp_ns=1, level=SafetyLevel.LAND, reason="probe"))
            seq += 1
            try:
                line = lines.get(timeout=0.2)
            except queue.Empty:
                continue
            key, _, value = line.partition(" ")
            if key == "skyhand/v1/sky1/safety":  # the probe's own Health comes on the same keys
                seen = value
        assert seen is not None, "the zenoh tool printed no safety message within 20 s"
        message = json.loads(seen)
        assert message["kind"] == "safety" and message["level"] == "land" and message["reason"] == "probe"
    finally:
        sub.terminate()
        sub.wait(5)
        bus.close()


def test_liveliness_get_lists_the_services_alive(router):
    bus = Bus(BusSettings(connect=[router]), "sky1", Service.COMMANDER, "cmd-1")
    try:
        out = subprocess.run(tool(router, "liveliness", "get", "-k", "skyhand/v1/sky1/alive/**"),
                             capture_output=True, text=True, timeout=30)
        keys = [json.loads(line)["key"] for line in out.stdout.splitlines() if line.strip()]
        assert f"skyhand/v1/sky1/alive/commander/cmd-1/{bus.claim.mark}" in keys, out.stdout + out.stderr
    finally:
        bus.close()


def test_the_decoder_stands_alone_on_msgpack_and_prints_what_skyhand_encodes():
    """An inspection laptop installs only zenoh-cli and deploy/zenoh-decoder: the decoder imports msgpack and
    nothing of Skyhand (no pydantic, no zenoh), and prints a message as Skyhand's own model dumps it."""
    from shared.codec import encode
    from shared.messages import Frame

    decoder_dir = Path(__file__).resolve().parent.parent / "deploy" / "zenoh-decoder"
    probe = ("import sys; sys.path.insert(0, sys.argv[1]); import skyhand_zenoh_decoder; "
             "print(sorted({m.split('.')[0] for m in sys.modules} & {'pydantic', 'shared', 'services', 'zenoh', "
             "'numpy'}))")
    out = subprocess.run([sys.executable, "-I", "-c", probe, str(decoder_dir)], capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr

    sys.path.insert(0, str(decoder_dir))
    try:
        import skyhand_zenoh_decoder
    finally:
        sys.path.remove(str(decoder_dir))
    safety = Safety(drone="sky1", seq=3, stamp_ns=1, level=SafetyLevel.HOVER, reason="probe")
    assert json.loads(skyhand_zenoh_decoder.decode_to_json("k", encode(safety))) == safety.model_dump(mode="json")
    frame = Frame(drone="sky1", seq=0, stamp_ns=1, width=2, height=2, jpeg=b"\xff\xd8" * 10, publish_ns=1)
    assert json.loads(skyhand_zenoh_decoder.decode_to_json("k", encode(frame)))["jpeg"] == "<20 bytes of JPEG>"
    assert json.loads(skyhand_zenoh_decoder.decode_to_json("k", b"\xc1"))["undecodable"].startswith("not msgpack")


def test_get_asks_the_drone_agent_for_the_state_now(router):
    from shared.messages import FlightState, Telemetry

    agent = Bus(BusSettings(connect=[router]), "sky1", Service.DRONE_AGENT, "agent-1")
    asker = Bus(BusSettings(connect=[router]), "sky1", Service.RECORDER, "asker")
    state = Telemetry(drone="sky1", stamp_ns=1, flight_state=FlightState.FLYING, position_m=(1.0, 0.0, 1.5),
                      velocity_mps=(0.0, 0.0, 0.0), yaw_rad=0.0, battery_pct=80.0, home_m=(0.0, 0.0, 0.0),
                      distance_to_operator_m=3.0, active_action="hover")
    try:
        agent.answer(Topic.STATUS, lambda: state)
        deadline = time.monotonic() + 15.0  # the queryable reaches the router a moment after it is declared
        answers = asker.ask(Topic.STATUS, Telemetry, timeout_s=2.0)
        while not answers and time.monotonic() < deadline:
            time.sleep(0.1)
            answers = asker.ask(Topic.STATUS, Telemetry, timeout_s=2.0)
        assert [(a.flight_state, a.battery_pct) for a in answers] == [(FlightState.FLYING, 80.0)]
        out = subprocess.run(tool(router, "get", "-s", "skyhand/v1/sky1/status", "--decoder", "skyhand"),
                             capture_output=True, text=True, timeout=30)
        replies = [json.loads(line) for line in out.stdout.splitlines() if line.strip().startswith("{")]
        assert any(r.get("kind") == "telemetry" and r.get("battery_pct") == 80.0 for r in replies), \
            out.stdout + out.stderr
    finally:
        asker.close()
        agent.close()
