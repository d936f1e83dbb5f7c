"""bench/link.py end to end, briefly: two namespaces, one limited rate, its table and key=value line."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from shared.config import data_dir

ROOT = Path(__file__).resolve().parent.parent
pytestmark = [pytest.mark.e2e, pytest.mark.skipif(
    shutil.which("ip") is None or shutil.which("tc") is None or not hasattr(os, "geteuid") or os.geteuid() != 0
    or data_dir() is None or not (data_dir() / "scenes").is_dir(),
    reason="needs root, iproute2 and the shared scenes")]


def test_a_limited_link_delivers_fewer_frames_later_and_every_ack():
    out = subprocess.run([sys.executable, "bench/link.py", "--rates", "0,2", "--seconds", "3"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    if out.returncode == 2 and "cannot build" in out.stderr:
        pytest.skip(out.stderr.strip().splitlines()[-1])
    assert out.returncode == 0, out.stderr[-2000:]
    last = dict(pair.split("=") for pair in out.stdout.strip().splitlines()[-1].split())
    assert float(last["frames_delivered_unlimited"]) > 0.95
    assert float(last["acks_delivered_unlimited"]) == 1.0 and float(last["acks_delivered_2mbit"]) == 1.0
    # 71 kB frames at 15 fps offer about 8.5 Mbit/s: a 2 Mbit/s link cannot carry them, and they wait.
    assert float(last["frames_delivered_2mbit"]) < 0.8
    assert float(last["frame_p99_ms_2mbit"]) > 5 * float(last["frame_p99_ms_unlimited"])


def test_with_recognition_onboard_gestures_cross_a_link_too_slow_for_frames():
    out = subprocess.run([sys.executable, "bench/link.py", "--rates", "0.5", "--seconds", "3", "--onboard"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    if out.returncode == 2 and "cannot build" in out.stderr:
        pytest.skip(out.stderr.strip().splitlines()[-1])
    assert out.returncode == 0, out.stderr[-2000:]
    assert "gestures in" in out.stdout
    last = dict(pair.split("=") for pair in out.stdout.strip().splitlines()[-1].split())
    assert int(last["gesture_bytes"]) < 4000  # one gesture message, not a frame
    # 15 gestures a second of about 1 kB fit 0.5 Mbit/s with room to spare: every one arrives, without queueing.
    assert float(last["gestures_delivered_0.5mbit"]) == 1.0 and float(last["acks_delivered_0.5mbit"]) == 1.0
    assert float(last["gesture_p99_ms_0.5mbit"]) < 100.0
