"""Fuzzing the bus payload decoder (shared/codec.py, shared/port.py ``accept``) with every message type: random
bytes, msgpack that is not a message, and messages whose fields have the wrong types or ranges. Nothing but a
DecodeError comes out, no handler is called for what was refused, and each reason is logged once."""

from __future__ import annotations

import logging
from typing import Any

import msgpack
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from shared.codec import DecodeError, DropLog, decode, encode
from shared.keys import Service, Topic
from shared.memory_bus import MemoryHub
from shared.messages import (
    KINDS,
    SCHEMA_VERSION,
    Action,
    ActionResult,
    Command,
    CommandAck,
    DropCounts,
    FlightState,
    Frame,
    Gesture,
    Health,
    Message,
    ModelStatus,
    ModelUpdate,
    Offload,
    Placement,
    Safety,
    ScenarioStatus,
    Telemetry,
)
from shared.port import accept
from shared.safety import SafetyLevel

DRONE = "sky1"

# One valid message of each kind, each field set, so a mutation can reach every field.
VALID: dict[str, Message] = {
    "frame": Frame(drone=DRONE, stamp_ns=1, width=4, height=3, jpeg=b"\xff\xd8", publish_ns=2,
                   landmarks_px=[(1.0, 2.0)] * 21),
    "telemetry": Telemetry(drone=DRONE, stamp_ns=1, flight_state=FlightState.FLYING, position_m=(1.0, 2.0, 3.0),
                           velocity_mps=(0.0, 0.0, 0.0), yaw_rad=0.1, battery_pct=80.0, home_m=(0.0, 0.0, 0.0),
                           distance_to_operator_m=2.0, active_action="hover"),
    "gesture": Gesture(drone=DRONE, stamp_ns=1, frame_seq=3, gesture="fist", score=0.9, frame_publish_ns=1,
                       received_ns=2, publish_ns=3, worker="w1", operator_distance_m=1.5),
    "command": Command(drone=DRONE, stamp_ns=1, action=Action.MOVE, name="forward", velocity_mps=(0.5, 0.0, 0.0),
                       duration_s=1.0, publish_ns=2),
    "command_ack": CommandAck(drone=DRONE, stamp_ns=1, command_seq=1, command_sender="c", name="land",
                              result=ActionResult.ACCEPTED, command_publish_ns=1, received_ns=2),
    "safety": Safety(drone=DRONE, stamp_ns=1, level=SafetyLevel.NOMINAL),
    "model_update": ModelUpdate(drone=DRONE, stamp_ns=1, onnx=b"x", labels=["a"], sha256="0" * 64),
    "model_status": ModelStatus(drone=DRONE, stamp_ns=1, worker="w1", offered_sha256="0" * 64, accepted=True,
                                model_hash="abc"),
    "scenario_status": ScenarioStatus(drone=DRONE, stamp_ns=1, scenario="demo", step=2),
    "health": Health(drone=DRONE, stamp_ns=1, service="drone-agent", instance="a1", uptime_s=3.5,
                     drops=DropCounts(forged=2, malformed=1), drops_total=3),
    "offload": Offload(drone=DRONE, stamp_ns=1, placement=Placement.ONBOARD, reason="edge slow", since_ns=1,
                       onboard_workers=["onboard"], onboard_alive=True, edge_age_p50_ms=90.0, edge_age_p90_ms=210.0,
                       edge_answered_fps=12.0, sent_fps=15.0, uplink_kbps=3200.0, fps=15.0, jpeg_quality=60,
                       scale=0.75),
}
assert set(VALID) == set(KINDS), "a message kind without a fuzzed example"

# Any msgpack value: what a stranger on the network can put in a field.
scalars = st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1) | st.floats() \
    | st.text(max_size=20) | st.binary(max_size=20)
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(st.text(max_size=8), inner, max_size=4), max_leaves=12)


def check_decoded(payload: bytes, expected: type[Message] | None = None) -> Message | None:
    """The decoder's contract: a valid message (one that survives its own round trip) or a DecodeError."""
    try:
        message = decode(payload) if expected is None else decode(payload, expected)
    except DecodeError as exc:
        assert exc.reason and len(exc.reason) < 2000
        return None
    assert isinstance(message, KINDS[message.kind])
    assert decode(encode(message)) == message
    return message


@given(st.binary(max_size=200))
@example(b"")
@example(b"\x91" * 100_000)  # nested deeper than msgpack's stack: its StackError is not a ValueError
@example(b"\xc1")  # the one byte msgpack never uses
def test_random_bytes_are_a_decode_error(payload: bytes) -> None:
    assert check_decoded(payload) is None


@given(values)
def test_msgpack_that_is_not_a_message_is_a_decode_error(value: Any) -> None:
    payload = msgpack.packb(value, use_bin_type=True)
    assert check_decoded(payload) is None


@given(st.sampled_from(sorted(KINDS)), st.data())
def test_a_message_with_a_field_of_the_wrong_type_or_range_is_refused_or_still_valid(kind: str, data: Any) -> None:
    fields = VALID[kind].model_dump(mode="python")
    name = data.draw(st.sampled_from([*sorted(fields), "not_a_field"]), label="field")
    fields[name] = data.draw(values, label="value")
    decoded = check_decoded(msgpack.packb(fields, use_bin_type=True), KINDS[kind])
    if decoded is not None:  # a value pydantic could take for that field (1 for 1.0, "a" for a str)
        assert name != "not_a_field"


@given(st.sampled_from(sorted(KINDS)), st.sampled_from(["seq", "stamp_ns"]), st.integers(max_value=-1))
def test_negative_counts_and_stamps_are_refused(kind: str, name: str, value: int) -> None:
    fields = VALID[kind].model_dump(mode="python") | {name: max(value, -(2**63))}
    assert check_decoded(msgpack.packb(fields, use_bin_type=True)) is None


@given(st.sampled_from(sorted(KINDS)), st.integers(min_value=0, max_value=200), st.integers(min_value=0, max_value=255))
def test_a_flipped_byte_in_a_valid_message_is_refused_or_still_valid(kind: str, at: int, xor: int) -> None:
    payload = bytearray(encode(VALID[kind]))
    payload[at % len(payload)] ^= xor
    check_decoded(bytes(payload))


@given(st.binary(max_size=100) | values.map(lambda v: msgpack.packb(v, use_bin_type=True)))
def test_accept_drops_bad_payloads_and_counts_them(payload: bytes) -> None:
    drops = DropLog(logging.getLogger("test.fuzz"))
    assert accept(payload, Command, DRONE, "sky1/cmd", drops) is None
    assert drops.total == 1


def test_a_command_for_another_drone_is_dropped() -> None:
    drops = DropLog(logging.getLogger("test.fuzz"))
    other = VALID["command"].model_copy(update={"drone": "sky2"})
    assert accept(encode(other), Command, DRONE, "sky1/cmd", drops) is None
    assert accept(encode(VALID["command"]), Command, DRONE, "sky1/cmd", drops) == VALID["command"]
    assert drops.total == 1


@pytest.fixture(scope="module")
def command_inbox() -> tuple[MemoryHub, str, list[Command], DropLog]:
    hub = MemoryHub()
    bus = hub.bus(DRONE, Service.DRONE_AGENT, "a1")
    received: list[Command] = []
    bus.subscribe(Topic.COMMAND, Command, received.append)
    return hub, bus.key(Topic.COMMAND), received, bus.drops


@given(st.binary(max_size=100) | values.map(lambda v: msgpack.packb(v, use_bin_type=True)))
def test_no_command_reaches_a_subscriber_from_bad_bytes(command_inbox: Any, payload: bytes) -> None:
    hub, key, received, drops = command_inbox
    before = drops.total
    hub.put_raw(key, payload)
    assert received == [] and drops.total == before + 1


def test_repeated_bad_input_is_logged_once_per_reason(caplog: pytest.LogCaptureFixture) -> None:
    hub = MemoryHub()
    bus = hub.bus(DRONE, Service.DRONE_AGENT, "a1")
    received: list[Command] = []
    bus.subscribe(Topic.COMMAND, Command, received.append)
    key = bus.key(Topic.COMMAND)
    wrong = msgpack.packb(VALID["command"].model_dump(mode="python") | {"action": "somersault"}, use_bin_type=True)
    with caplog.at_level(logging.WARNING):
        for _ in range(50):
            hub.put_raw(key, b"garbage")
            hub.put_raw(key, wrong)
            hub.put_raw(key, msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "command"}))
    assert received == [] and bus.drops.total == 150
    lines = [r.getMessage() for r in caplog.records if "dropped a message" in r.getMessage()]
    assert len(lines) == 3, lines
    assert any("invalid command: action" in line for line in lines)
