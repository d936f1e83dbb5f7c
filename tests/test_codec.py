import msgpack
import pytest

from shared.codec import DecodeError, DropLog, decode, encode
from shared.messages import SCHEMA_VERSION, Action, Command, Frame, Gesture, Hand, Safety, SafetyLevel


def _frame(**kw) -> Frame:
    base = dict(drone="sky1", seq=7, stamp_ns=1_000, width=1280, height=720, jpeg=b"\xff\xd8jpeg\xff\xd9",
                publish_ns=2_000)
    base.update(kw)
    return Frame(**base)


def test_round_trip_every_kind():
    messages = [
        _frame(),
        _frame(landmarks_px=[(1.0, 2.0)] * 21),
        Gesture(drone="sky1", seq=1, stamp_ns=5, frame_seq=3, gesture="fist", score=0.9,
                hands=[Hand(gesture="fist", score=0.9, handedness="Right", box_px=(1, 2, 3, 4),
                            landmarks=[(0.1, 0.2, 0.0)] * 21)],
                frame_publish_ns=6, received_ns=7, publish_ns=8, timings_ms={"decode": 1.5}, worker="w1"),
        Command(drone="sky1", seq=2, stamp_ns=9, action=Action.MOVE, name="forward", velocity_mps=(0.5, 0, 0),
                duration_s=1.2, publish_ns=10),
        Safety(drone="sky1", seq=3, stamp_ns=11, level=SafetyLevel.HOVER, reason="gestures stale"),
    ]
    for message in messages:
        decoded = decode(encode(message), type(message))
        assert decoded == message
        assert type(decoded) is type(message)


def test_jpeg_stays_binary():
    raw = msgpack.unpackb(encode(_frame()), raw=False)
    assert isinstance(raw["jpeg"], bytes)


@pytest.mark.parametrize("payload, reason", [
    (b"\xc1\xc1garbage", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "expected a map"),
    (msgpack.packb({"kind": "frame"}), "unsupported schema version None"),
    (msgpack.packb({"schema_version": SCHEMA_VERSION, "kind": "teleport"}), "unknown message kind 'teleport'"),
])
def test_malformed_bytes_give_clear_reasons(payload, reason):
    with pytest.raises(DecodeError) as exc:
        decode(payload)
    assert reason in exc.value.reason


def test_wrong_version_is_refused():
    raw = msgpack.unpackb(encode(_frame()), raw=False)
    raw["schema_version"] = SCHEMA_VERSION - 1
    with pytest.raises(DecodeError, match=f"unsupported schema version {SCHEMA_VERSION - 1}"):
        decode(msgpack.packb(raw, use_bin_type=True))


def test_invalid_field_names_the_field():
    raw = msgpack.unpackb(encode(_frame()), raw=False)
    raw["seq"] = -1
    with pytest.raises(DecodeError, match="invalid frame: seq"):
        decode(msgpack.packb(raw, use_bin_type=True))


def test_unknown_field_is_refused():
    raw = msgpack.unpackb(encode(_frame()), raw=False)
    raw["surprise"] = 1
    with pytest.raises(DecodeError, match="surprise"):
        decode(msgpack.packb(raw, use_bin_type=True))


def test_wrong_kind_for_the_key():
    with pytest.raises(DecodeError, match="expected a gesture message"):
        decode(encode(_frame()), Gesture)


def test_age():
    assert _frame(stamp_ns=1_000_000_000).age_s(at_ns=3_500_000_000) == pytest.approx(2.5)


def test_drop_log_logs_each_reason_once(caplog):
    import logging

    drops = DropLog(logging.getLogger("t"))
    with caplog.at_level(logging.WARNING):
        for _ in range(5):
            drops.drop("k", "not msgpack")
        drops.drop("k", "other")
    assert drops.total == 6
    assert len(caplog.records) == 2
