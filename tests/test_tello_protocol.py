"""The Tello's wire format without sockets: the state string, the replies, rc, and H.264 video from a real encoder."""

from __future__ import annotations

import logging
import math

import pytest
from h264_units import datagrams, encoded

from services.drone_agent.tello.backend import TelloConfig, TelloVehicle, return_velocity
from services.drone_agent.tello.protocol import (
    RC_FULL_SCALE_MPS,
    GarbledState,
    ReplyKind,
    TelloState,
    action_result,
    format_rc,
    format_state,
    parse_rc,
    parse_reply,
    parse_state,
    rc_sticks,
    sticks_velocity,
)
from services.drone_agent.tello.video import DATAGRAM_BYTES, NewestFrameDecoder, insert_capture_sei, read_capture_ns
from services.drone_agent.vehicle import BodyVelocity
from shared.messages import ActionResult

REAL = (b"pitch:0;roll:-1;yaw:-45;vgx:3;vgy:0;vgz:-1;templ:66;temph:68;tof:6553;h:80;bat:87;baro:118.26;time:12;"
        b"agx:7.00;agy:0.00;agz:-997.00;\r\n")
EDU = b"mid:-1;x:-100;y:-100;z:-100;mpry:-1,-1,-1;" + REAL


def test_a_state_string_parses_into_typed_fields_and_formats_back():
    state = parse_state(REAL)
    assert (state.yaw, state.vgx, state.vgz, state.h, state.bat, state.tof) == (-45, 3, -1, 80, 87, 6553)
    assert state.baro == pytest.approx(118.26) and state.agz == pytest.approx(-997.0)
    assert parse_state(EDU) == state  # a Tello EDU's mission-pad fields are ignored
    assert parse_state(format_state(state)) == state
    assert format_state(TelloState(bat=50)).endswith(b";\r\n")


@pytest.mark.parametrize("garbled, why", [
    (b"pitch:0;roll:0;yaw:abc;" + REAL[24:], "yaw is 'abc'"),
    (REAL[:60], "missing"),
    (b"\xff\xfe\x00garbage", "not ASCII"),
    (b"pitch0;roll:0", "has no ':'"),
    (REAL.replace(b"baro:118.26", b"baro:nan"), "baro"),
])
def test_a_garbled_state_string_raises_a_typed_error_saying_what_was_wrong(garbled, why):
    with pytest.raises(GarbledState, match=why):
        parse_state(garbled)


def test_replies_are_classified_and_mapped_to_typed_results():
    assert parse_reply(b"ok").kind is ReplyKind.OK
    motor = parse_reply(b"error Motor stop\r\n")
    assert motor.kind is ReplyKind.ERROR and motor.text == "error Motor stop"
    assert action_result(motor) is ActionResult.FAILED
    assert action_result(parse_reply(b"error")) is ActionResult.FAILED
    assert action_result(parse_reply(b"error"), battery_low=True) is ActionResult.DENIED_BATTERY
    assert action_result(parse_reply(b"error Low battery")) is ActionResult.DENIED_BATTERY
    assert parse_reply(b"87\r\n").kind is ReplyKind.VALUE
    assert action_result(parse_reply(b"unknown command: flipz")) is ActionResult.UNSUPPORTED
    assert action_result(parse_reply(b"ok")) is ActionResult.ACCEPTED
    from services.drone_agent.tello.protocol import TIMED_OUT
    assert action_result(TIMED_OUT) is ActionResult.TIMEOUT


def test_rc_channels_are_right_forward_up_clockwise_and_clamped():
    sticks = rc_sticks(BodyVelocity(forward=0.5, left=0.2, up=-0.3, yaw_rate=math.radians(50)))
    assert sticks == (-20, 50, -30, -50)
    assert format_rc(sticks) == "rc -20 50 -30 -50" and parse_rc("rc -20 50 -30 -50") == sticks
    assert rc_sticks(BodyVelocity(forward=5.0, left=-9.0)) == (100, 100, 0, 0)
    applied = sticks_velocity(rc_sticks(BodyVelocity(forward=5.0)))
    assert applied.forward == pytest.approx(RC_FULL_SCALE_MPS)
    assert parse_rc("forward 50") is None and parse_rc("rc 1 2 x 4") is None


def test_return_home_velocity_points_home_and_is_capped():
    vx, vy = return_velocity((3.0, 1.0), (1.0, 1.0), speed=0.5, gain=1.0)
    assert (vx, vy) == pytest.approx((-0.5, 0.0))
    vx, vy = return_velocity((1.1, 1.0), (1.0, 1.0), speed=0.5, gain=1.0)
    assert (vx, vy) == pytest.approx((-0.1, 0.0))
    assert return_velocity((1.0, 1.0), (1.0, 1.0), 0.5, 1.0) is None


def test_garbled_state_is_logged_once_and_the_next_good_one_is_used(caplog):
    vehicle = TelloVehicle(TelloConfig(bind="127.0.0.1", state_port=_free_udp(), video_port=_free_udp()))
    try:
        with caplog.at_level(logging.WARNING, "skyhand.tello"):
            for _ in range(3):
                vehicle._on_state(b"pitch:0;roll:zz", 1)
            vehicle._on_state(REAL, 2)
        assert sum("garbled" in r.message for r in caplog.records) == 1
        assert vehicle.state().battery_pct == 87.0 and vehicle.state().position_m[2] == pytest.approx(0.8)
        assert vehicle.state().yaw_rad == pytest.approx(math.radians(180 + 45) - 2 * math.pi)
    finally:
        vehicle.link.close()


def _free_udp() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _encoded(n: int) -> list[bytes]:
    return encoded(n, (96, 128), gop=5)  # keyframes at 0, 5 and 10: the resync test counts on the one at 5


def test_real_h264_decodes_with_the_capture_time_from_the_sei_and_only_the_newest_frame_is_kept():
    units = _encoded(4)
    assert [read_capture_ns(u) for u in units] == [1_000_000, 1_000_001, 1_000_002, 1_000_003]
    decoder = NewestFrameDecoder()
    fresh = [decoder.feed(d, arrival_ns=5) for d in datagrams(units[0])]
    assert fresh[-1] and not any(fresh[:-1])  # the frame comes out with its last datagram, not one frame later
    frame, capture_ns = decoder.take()  # type: ignore[misc]
    assert (frame.width, frame.height, capture_ns) == (128, 96, 1_000_000)
    assert decoder.take() is None  # once
    for unit in units[1:]:
        for d in datagrams(unit):
            decoder.feed(d, arrival_ns=7)
    assert decoder.take()[1] == 1_000_003 and decoder.dropped == 2  # type: ignore[index]


def test_without_an_sei_the_capture_time_is_the_arrival_of_the_frames_first_datagram():
    unit = _encoded(1)[0]
    at = unit.find(b"\x00\x00\x00\x01\x06\x05\x18")
    plain = unit[:at] + unit[at + len(insert_capture_sei(b"", 1_000_000)) - 0:]
    assert read_capture_ns(plain) is None
    decoder = NewestFrameDecoder()
    for i, d in enumerate(datagrams(plain)):
        decoder.feed(d, arrival_ns=100 + i)
    assert decoder.take()[1] == 100  # type: ignore[index]


def test_a_truncated_packet_is_logged_once_and_the_decoder_resyncs_at_the_next_keyframe(caplog):
    units = _encoded(12)
    decoder = NewestFrameDecoder()
    with caplog.at_level(logging.WARNING, "skyhand.tello.video"):
        for d in datagrams(units[0]):
            decoder.feed(d, 1)
        decoder.take()
        for unit in units[1:3]:  # cut in half: garbage for the decoder
            decoder.feed(unit[:len(unit) // 2][:DATAGRAM_BYTES - 1], 1)
        decoder.feed(b"\x00\x00\x00\x01\x65" + bytes(range(256)) * 3, 1)
        for unit in units[5:]:  # from the keyframe at frame 5 on
            for d in datagrams(unit):
                decoder.feed(d, 1)
    got = decoder.take()
    assert got is not None and got[1] == 1_000_011
    warnings = [r for r in caplog.records if "resyncs" in r.message]
    assert decoder.errors >= 1 and len(warnings) == 1
