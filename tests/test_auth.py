"""The command channel's authentication (shared.auth): forged, altered, replayed, stale and unsigned commands, safety
verdicts and model updates are dropped and counted before any handler sees them; keys live in owner-only files."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from shared import auth
from shared.codec import decode, encode
from shared.keys import Service, Topic
from shared.memory_bus import MemoryHub
from shared.messages import Action, Command, Safety, Telemetry, now_ns
from shared.port import QoS
from shared.safety import SafetyLevel
from shared.stamp import Stamp

ROOT = Path(__file__).resolve().parent.parent
KEY = bytes(range(32))
OTHER = bytes(range(1, 33))


def command(name: str = "forward", velocity: tuple[float, float, float] = (0.5, 0.0, 0.0)) -> Command:
    t = now_ns()
    return Command(stamp_ns=t, action=Action.MOVE, name=name, velocity_mps=velocity, duration_s=1.2, publish_ns=t)


def signed(message, key: bytes = KEY, sender: str = "commander-1"):
    return Stamp("sky1", sender, key)(message)


def test_a_signed_command_passes_and_anything_changed_or_keyless_is_rejected_with_its_reason():
    verifier = auth.Verifier(KEY)
    good = signed(command())
    assert good.auth and good.signed_ns > 0
    assert verifier.reject_reason(good, now_ns()) is None
    altered = signed(command()).model_copy(update={"velocity_mps": (-0.5, 0.0, 0.0)})
    assert "forged or altered" in verifier.reject_reason(altered, now_ns())
    stranger = signed(command(), key=OTHER)
    assert "forged or altered" in verifier.reject_reason(stranger, now_ns())
    impostor = signed(command()).model_copy(update={"sender": "commander-2"})  # the sender is signed too
    assert "forged or altered" in verifier.reject_reason(impostor, now_ns())
    unsigned = Stamp("sky1", "commander-1")(command())
    assert "unsigned command" in verifier.reject_reason(unsigned, now_ns())


def test_a_replay_is_rejected_inside_the_window_and_after_it():
    verifier = auth.Verifier(KEY, window_s=2.0)
    first, second = signed(command("a")), signed(command("b"))
    assert verifier.reject_reason(second, now_ns()) is None
    assert "replayed" in verifier.reject_reason(second, now_ns())  # the same message again
    assert "replayed" in verifier.reject_reason(first, now_ns())  # an older one from the same sender
    later = signed(command("c"))
    assert "outside the 2.0 s window" in verifier.reject_reason(later, later.signed_ns + 3_000_000_000)
    early = signed(command("d"))
    assert "outside" in verifier.reject_reason(early, early.signed_ns - 3_000_000_000)  # a clock far ahead
    other_sender = signed(command("e"), sender="commander-9")  # each sender counts on its own
    assert verifier.reject_reason(other_sender, now_ns()) is None


def test_safety_verdicts_are_signed_but_telemetry_and_frames_are_not():
    verifier = auth.Verifier(KEY)
    verdict = signed(Safety(stamp_ns=now_ns(), level=SafetyLevel.NOMINAL), sender="safety-1")
    assert verdict.auth and verifier.reject_reason(verdict, now_ns()) is None
    forged_verdict = Stamp("sky1", "safety-1")(Safety(stamp_ns=now_ns(), level=SafetyLevel.NOMINAL))
    assert verifier.reject_reason(forged_verdict, now_ns()) is not None
    telemetry = Stamp("sky1", "agent-1", KEY)(Telemetry(
        stamp_ns=now_ns(), flight_state="landed", position_m=(0, 0, 0), velocity_mps=(0, 0, 0), yaw_rad=0.0,
        battery_pct=90.0, home_m=(0, 0, 0), distance_to_operator_m=1.5, active_action="landed"))
    assert telemetry.auth == "" and verifier.reject_reason(telemetry, now_ns()) is None
    assert auth.Verifier(None).reject_reason(forged_verdict, now_ns()) is None  # no key: the channel is open


def test_the_agents_bus_drops_and_counts_what_a_stranger_sends_and_delivers_the_commanders():
    hub = MemoryHub()
    agent = hub.bus("sky1", Service.DRONE_AGENT, "agent-1", KEY)
    received: list[Command] = []
    agent.subscribe(Topic.COMMAND, Command, received.append)
    commander = hub.bus("sky1", Service.COMMANDER, "commander-1", KEY).publisher(Topic.COMMAND, QoS.COMMAND)
    sent = commander.put(command("forward"))
    hub.bus("sky1", Service.COMMANDER, "intruder", OTHER).publisher(Topic.COMMAND, QoS.COMMAND).put(command("x"))
    hub.bus("sky1", Service.COMMANDER, "open", None).publisher(Topic.COMMAND, QoS.COMMAND).put(command("y"))
    hub.put(agent.key(Topic.COMMAND), sent)  # the commander's own command captured and sent again
    assert [c.name for c in received] == ["forward"]
    reasons = " | ".join(agent.drops.counts)
    assert agent.drops.total == 3, agent.drops.counts
    assert "forged or altered" in reasons and "unsigned" in reasons and "replayed" in reasons


def test_a_key_file_is_owner_only_never_silently_replaced_and_found_in_order(tmp_path, monkeypatch):
    monkeypatch.delenv("SKYHAND_KEY_FILE", raising=False)
    monkeypatch.delenv("SKYHAND_KEY", raising=False)
    monkeypatch.setenv("SKYHAND_KEYS_DIR", str(tmp_path / "keys"))
    assert auth.find_key("sky1") is None
    path = auth.default_key_path("sky1")
    auth.write_key(path, KEY)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    with pytest.raises(auth.KeyFileError, match="already holds a key"):
        auth.write_key(path, OTHER)
    assert auth.find_key("sky1") == (KEY, f"file {path}")
    monkeypatch.setenv("SKYHAND_KEY", OTHER.hex())
    assert auth.find_key("sky1")[0] == OTHER  # the environment before the keys folder
    other_file = tmp_path / "other.key"
    auth.write_key(other_file, KEY)
    assert auth.find_key("sky1", key_file=str(other_file))[0] == KEY  # an explicit setting before everything
    (tmp_path / "bad.key").write_text("not hex\n")
    with pytest.raises(auth.KeyFileError, match="not a hex key"):
        auth.find_key("sky1", key_file=str(tmp_path / "bad.key"))
    with pytest.raises(auth.KeyFileError, match="32 bytes"):
        auth.parse_key("abcd", "test")


def test_skyhand_keys_creates_installs_and_shows_a_fingerprint_never_the_key(tmp_path):
    env = {**os.environ, "SKYHAND_KEYS_DIR": str(tmp_path / "keys")}
    env.pop("SKYHAND_KEY_FILE", None)
    env.pop("SKYHAND_KEY", None)

    def skyhand(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "services.cli", "keys", *args], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=60)

    missing = skyhand("show", "--drone", "sky2")
    assert missing.returncode == 1 and "no key for drone sky2" in missing.stdout
    made = skyhand("create", "--drone", "sky2", "--out", str(tmp_path / "made.key"))
    assert made.returncode == 0, made.stderr
    key = (tmp_path / "made.key").read_text().strip()
    assert len(key) == 64 and key not in made.stdout and auth.fingerprint(bytes.fromhex(key)) in made.stdout
    installed = skyhand("install", "--drone", "sky2", str(tmp_path / "made.key"))
    assert installed.returncode == 0, installed.stderr
    shown = skyhand("show", "--drone", "sky2")
    assert shown.returncode == 0 and auth.fingerprint(bytes.fromhex(key)) in shown.stdout and key not in shown.stdout
    again = skyhand("install", "--drone", "sky2", str(tmp_path / "made.key"))
    assert again.returncode == 2 and "--force" in again.stderr


def test_the_signature_covers_the_encoded_message_as_it_travels():
    message = signed(command())
    assert decode(encode(message), Command) == message
    assert auth.Verifier(KEY).reject_reason(decode(encode(message), Command), now_ns()) is None
