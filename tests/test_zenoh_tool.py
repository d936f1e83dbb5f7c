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
    sub = subprocess.Popen(tool(router, "subscribe", "-k", "skyhand/v1/sky1/**", "--decoder", "skyhand"),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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
            if json.loads(line).get("kind") == "safety":  # the probe's own Health comes on the same keys
                seen = line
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
