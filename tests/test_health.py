"""Every service's Health: its drops by category (each reason the verifier and the decoder word, read back by
shared.codec.drop_category), on its own key, over memory and over Zenoh, and what the router lets each role put."""

from __future__ import annotations

import logging
import threading
import time

import msgpack
import pytest
from pydantic import ValidationError
from waiting import wait_until

from shared import auth, keys
from shared.access import access_control, role_keys
from shared.bus import Bus, QoS
from shared.codec import DecodeError, DropLog, decode, drop_category, encode
from shared.config import BusSettings
from shared.keys import Service, Topic
from shared.memory_bus import MemoryHub
from shared.messages import (
    SCHEMA_VERSION,
    Action,
    Command,
    DropCategory,
    DropCounts,
    Health,
    Message,
    ModelUpdate,
    Safety,
    now_ns,
)
from shared.port import accept
from shared.safety import SafetyLevel

KEY, OTHER_KEY = b"k" * 32, b"o" * 32


def command(name: str = "hover") -> Command:
    t = now_ns()
    return Command(drone="sky1", sender="commander-1", stamp_ns=t, action=Action.HOVER, name=name, publish_ns=t)


SIGNED = {"command": command(), "safety": Safety(drone="sky1", sender="m", stamp_ns=1, level=SafetyLevel.LAND),
          "model_update": ModelUpdate(drone="sky1", sender="op", stamp_ns=1, onnx=b"x", labels=["a"],
                                      sha256="0" * 64)}
assert set(SIGNED) == auth.SIGNED_KINDS, "a signed kind without an example here"


def verifier_reasons(message: Message) -> dict[DropCategory, str]:
    """The Verifier's reason for each way ``message`` can fail, made by the Verifier itself."""
    now = now_ns()
    verifier = auth.Verifier(KEY)
    reasons = {
        DropCategory.UNSIGNED: verifier.reject_reason(message, now),
        DropCategory.FORGED: verifier.reject_reason(auth.sign(message, OTHER_KEY, now), now),
        DropCategory.EXPIRED: verifier.reject_reason(auth.sign(message, KEY, now - 10 * 10**9), now),
    }
    genuine = auth.sign(message, KEY, now)
    assert verifier.reject_reason(genuine, now) is None
    reasons[DropCategory.REPLAYED] = verifier.reject_reason(genuine, now)
    assert all(reasons.values()), reasons
    return {category: str(reason) for category, reason in reasons.items()}


def decoder_reason(payload: bytes, expected: type[Message] | None = None) -> str:
    with pytest.raises(DecodeError) as caught:
        decode(payload) if expected is None else decode(payload, expected)
    return caught.value.reason


class Reasons(DropLog):
    """A DropLog that keeps each reason as worded."""

    def __init__(self) -> None:
        super().__init__(logging.getLogger("test.health"))
        self.reasons: list[str] = []

    def drop(self, key: str, reason: str, category: DropCategory | None = None) -> None:
        self.reasons.append(reason)
        super().drop(key, reason, category)


def wrong_drone_reason() -> str:
    drops = Reasons()
    assert accept(encode(SIGNED["safety"].model_copy(update={"drone": "other"})), Safety, "sky1", "k", drops) is None
    return drops.reasons[-1]


DECODER_REASONS = {
    "not msgpack": lambda: decoder_reason(b"\xc1"),
    "not a map": lambda: decoder_reason(msgpack.packb([1, 2])),
    "old schema": lambda: decoder_reason(msgpack.packb({"schema_version": SCHEMA_VERSION - 1, "kind": "safety"})),
    "unknown kind": lambda: decoder_reason(msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "nope"})),
    "wrong kind": lambda: decoder_reason(encode(SIGNED["safety"]), Command),
    "wrong kind with a long name": lambda: decoder_reason(encode(SIGNED["safety"]), ModelUpdate),
    "invalid field": lambda: decoder_reason(msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "command"})),
    "invalid signed field": lambda: decoder_reason(
        msgpack.packb({**SIGNED["model_update"].model_dump(), "sha256": "short"})),
}


@pytest.mark.parametrize("kind", sorted(SIGNED))
def test_each_verifier_reason_has_its_category(kind):
    for category, reason in verifier_reasons(SIGNED[kind]).items():
        assert drop_category(reason) is category, reason


@pytest.mark.parametrize("case", sorted(DECODER_REASONS))
def test_each_decoder_reason_is_malformed(case):
    assert drop_category(DECODER_REASONS[case]()) is DropCategory.MALFORMED


def test_another_drones_message_is_wrong_drone_and_anything_else_other():
    assert drop_category(wrong_drone_reason()) is DropCategory.WRONG_DRONE
    assert drop_category("a frame of zero or negative size") is DropCategory.OTHER
    assert drop_category("") is DropCategory.OTHER
    # The words alone, out of place, are not a category: the match is on the reason's shape.
    assert drop_category("not forged or altered command: fine") is DropCategory.OTHER


def test_the_drop_log_counts_by_category_and_health_must_add_up():
    drops = DropLog(logging.getLogger("test.health"))
    for reason in (*verifier_reasons(command()).values(), "not msgpack (ExtraData)", "something new"):
        drops.drop("k", reason)
    drops.drop("k", "unreadable jpeg", DropCategory.MALFORMED)
    counts = drops.by_category()
    assert counts == DropCounts(forged=1, unsigned=1, replayed=1, expired=1, malformed=2, other=1)
    assert counts.total == drops.total == 7
    with pytest.raises(ValidationError, match="drops_total"):
        Health(stamp_ns=1, service="drone-agent", instance="a", uptime_s=1.0, drops=counts, drops_total=6)


def test_health_keys_parse_back_and_each_service_role_may_put_only_its_own():
    key = keys.health("sky1", Service.VISION_WORKER, "edge-a")
    assert key == "skyhand/v1/sky1/health/vision-worker/edge-a"
    parsed = keys.parse(key)
    assert (parsed.health, parsed.service, parsed.instance, parsed.topic) == (True, Service.VISION_WORKER,
                                                                              "edge-a", None)
    assert not keys.parse(keys.topic("sky1", Topic.COMMAND)).health
    with pytest.raises(keys.KeyGrammarError):
        keys.parse("skyhand/v1/sky1/health/ghost/x")
    assert "skyhand/v1/*/health/vision-worker/*" in role_keys("vision-worker")
    assert not any("health" in k for k in role_keys("observer") + role_keys("operator"))
    rules = {r["id"]: r for r in access_control({"edge": ["vision-worker"]})["rules"]}
    assert "skyhand/v1/*/health/vision-worker/*" in rules["vision-worker-publishes"]["key_exprs"]
    assert not any("health/drone-agent" in k for k in rules["vision-worker-publishes"]["key_exprs"])


def test_over_memory_a_forged_command_shows_in_the_agents_health_and_a_one_off_command_sends_none():
    hub = MemoryHub()
    agent = hub.bus("sky1", Service.DRONE_AGENT, "agent-1", KEY)
    stranger = hub.bus("sky1", Service.RECORDER, "stranger", OTHER_KEY)
    got: list[Command] = []
    agent.subscribe(Topic.COMMAND, Command, got.append)
    stranger.publisher(Topic.COMMAND, QoS.COMMAND).put(command())
    sent = agent.publish_health()
    assert got == [] and sent is not None
    assert (sent.service, sent.instance, sent.drops.forged, sent.drops_total) == ("drone-agent", "agent-1", 1, 1)
    assert hub.sent[-1] == (keys.health("sky1", Service.DRONE_AGENT, "agent-1"), sent)
    assert stranger.publish_health() is None


def test_over_zenoh_a_forged_command_to_a_drone_agent_shows_in_its_published_health(router, tmp_path):
    from services.status import collect, summarise

    ours, theirs = tmp_path / "sky1.key", tmp_path / "stranger.key"
    auth.write_key(ours, auth.new_key())
    auth.write_key(theirs, auth.new_key())
    fast = BusSettings(connect=[router], key_file=str(ours), health_period_s=0.1)
    agent = Bus(fast, "sky1", Service.DRONE_AGENT, "agent-1")
    stranger = Bus(BusSettings(connect=[router], key_file=str(theirs)), "sky1", Service.RECORDER, "intruder")
    observer = Bus(BusSettings(connect=[router], key_file=str(ours)), "sky1", Service.RECORDER, "observer")
    heard: list[Health] = []
    lock = threading.Lock()

    def on_health(h: Health) -> None:
        with lock:
            heard.append(h)

    def agents_forged() -> int | None:
        with lock:
            mine = [h for h in heard if (h.service, h.instance) == ("drone-agent", "agent-1")]
        return mine[-1].drops.forged if mine else None

    got: list[Command] = []
    try:
        agent.subscribe(Topic.COMMAND, Command, got.append)
        observer.subscribe_health(on_health)
        assert wait_until(lambda: agents_forged() == 0, 5.0), heard  # published with nothing dropped yet
        stranger.publisher(Topic.COMMAND, QoS.COMMAND).put(command())
        assert wait_until(lambda: agents_forged() == 1, 5.0), agent.drops.counts
        assert got == []
        with lock:
            assert all(h.sender == "agent-1" and h.drone == "sky1" for h in heard)
            assert not any(h.service == "recorder" for h in heard)  # one-off commands send none
        # A Health that names the agent, put on another service's key: not the agent's, whatever it says.
        claimed = agent.health().model_copy(update={"drone": "sky1", "instance": "agent-2"})
        stranger.session.put(keys.health("sky1", Service.VISION_WORKER, "w"), encode(claimed))
        assert wait_until(lambda: any("on another's key" in k for k in observer.drops.counts), 5.0)
        with lock:
            assert not any(h.instance == "agent-2" for h in heard)
        report = summarise(collect(observer, 0.5))
        assert "  drops           drone-agent agent-1: forged 1" in report.lines
        assert report.warnings == ["1 forged message dropped by drone-agent agent-1"]
    finally:
        for bus in (agent, stranger, observer):
            bus.close()


def test_closing_a_bus_stops_its_health(router):
    before = {t.name for t in threading.enumerate()}
    bus = Bus(BusSettings(connect=[router], health_period_s=0.05), "sky1", Service.COMMANDER, "c1")
    assert any(t.name == "health-commander" for t in threading.enumerate() if t.name not in before)
    bus.close()
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and any(t.name == "health-commander" for t in threading.enumerate()):
        time.sleep(0.02)
    assert not any(t.name == "health-commander" for t in threading.enumerate())
