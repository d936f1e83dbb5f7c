"""Fuzzing what the vehicles send the drone agent: Tello state strings and replies
(services/drone_agent/tello/protocol.py), MAVLink bytes through the MAVLink backend's receive path
(services/drone_agent/mavlink/link.py into view.py) and H.264 datagrams into NewestFrameDecoder
(services/drone_agent/h264_udp.py). Nothing raises but each decoder's own error, bad input never reads as an accepted
action or a non-finite position, and each kind of fault is logged once."""

from __future__ import annotations

import logging
import math
import struct
from typing import Any

import numpy as np
import pytest
from h264_units import encoded
from hypothesis import example, given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mav

from services.drone_agent.h264_udp import DATAGRAM_BYTES, NewestFrameDecoder
from services.drone_agent.mavlink.link import MavlinkLink
from services.drone_agent.mavlink.sequences import Frames
from services.drone_agent.mavlink.view import VehicleView
from services.drone_agent.tello.backend import TelloConfig, TelloVehicle
from services.drone_agent.tello.protocol import (
    FLOAT_FIELDS,
    INT_FIELDS,
    GarbledState,
    ReplyKind,
    TelloState,
    action_result,
    format_state,
    parse_rc,
    parse_reply,
    parse_state,
)
from shared.messages import ActionResult

# ------------------------------------------------------------------ Tello state strings and replies
numbers = st.integers().map(str) | st.floats().map(str) | st.text(max_size=6) \
    | st.sampled_from(["", "-", "1e999", "nan", "inf", "0x10", "1_0", " 7 ", "١٢"])
state_fields = st.dictionaries(st.sampled_from([*INT_FIELDS, *FLOAT_FIELDS, "mid", "x", "mpry"]) | st.text(max_size=4),
                               numbers, max_size=20)


def check_state(data: bytes | str) -> TelloState | None:
    try:
        return parse_state(data)
    except GarbledState as exc:
        assert str(exc)
        return None


@given(st.binary(max_size=200) | st.text(max_size=200))
@example(b"\xff\xfe")
def test_random_state_datagrams_are_a_state_or_garbled(data: bytes | str) -> None:
    check_state(data)


@given(state_fields, st.sampled_from([";", ";;", "; ", ";\r\n"]))
def test_state_strings_with_wrong_values_are_a_state_or_garbled(fields: dict[str, str], sep: str) -> None:
    text = sep.join(f"{k}:{v}" for k, v in fields.items()) + ";\r\n"
    state = check_state(text)
    if state is not None:
        assert all(math.isfinite(getattr(state, k)) for k in FLOAT_FIELDS)
        assert check_state(format_state(state)) is not None


@given(st.binary(max_size=60))
@example(b"ok")
@example(b" OK\r\n")
@example(b"87")  # a read reply, arriving as an action's answer
@example(b"\xff\xfeok")
def test_only_an_ok_reply_reads_as_an_accepted_action(data: bytes) -> None:
    reply = parse_reply(data)
    result = action_result(reply)
    assert isinstance(result, ActionResult)
    assert result.accepted == (reply.kind is ReplyKind.OK)
    assert (reply.kind is ReplyKind.OK) == (data.decode("utf-8", errors="replace").strip().lower() == "ok")


@given(st.text(max_size=40) | st.lists(numbers, min_size=4, max_size=4).map(lambda p: "rc " + " ".join(p)))
@example("rc inf 0 0 0")  # OverflowError: float("inf") is no int
@example("rc nan 0 0 0")
def test_rc_commands_parse_or_are_none(command: str) -> None:
    sticks = parse_rc(command)
    assert sticks is None or (len(sticks) == 4 and all(isinstance(v, int) for v in sticks))


@pytest.fixture(scope="module")
def tello() -> Any:
    vehicle = TelloVehicle(TelloConfig(host="127.0.0.1", bind="127.0.0.1"))  # never connected: no socket is bound
    yield vehicle
    vehicle.link.close()
    vehicle.video.close()


def test_a_stream_of_garbled_states_is_logged_once_per_kind(tello: TelloVehicle,
                                                            caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(3)
    good = format_state(TelloState(bat=80, h=0)).decode()
    garbage = [rng.bytes(int(n)) for n in rng.integers(1, 120, 100)]
    garbage += [f"k{i}x;{good}".encode() for i in range(50)]  # a field without ':' named differently each time
    garbage += [good.replace("bat:80", f"bat:{i}.5x").encode() for i in range(50)]
    with caplog.at_level(logging.WARNING, "skyhand.tello"):
        for data in garbage:
            tello._on_state(data, 1)
    lines = [r.getMessage() for r in caplog.records if "garbled" in r.getMessage()]
    assert 2 <= len(lines) <= 5, lines  # not ASCII, no ':', a bad number (and missing fields)
    tello._on_state(good.encode(), 2)
    assert tello.tracker.state is not None and tello.tracker.state.bat == 80


# ------------------------------------------------------------------ MAVLink bytes into the receive path
class BytesConnection:
    """pymavlink's parser over a byte string, answering recv_match as a connection does (robust parsing on, as
    mavutil sets it): one message per call, then None and the link told to stop."""

    def __init__(self, data: bytes, link: MavlinkLink) -> None:
        self.mav = mav.MAVLink(None)
        self.mav.robust_parsing = True
        self._data, self._link, self._calls = data, link, 0

    def recv_match(self, blocking: bool, timeout: float) -> Any:
        self._calls += 1
        chunk, self._data = self._data, b""
        try:
            msg = self.mav.parse_char(chunk)
        finally:
            if self._calls > 2000:
                self._link._stop.set()
        if msg is None:
            self._link._stop.set()
        return msg

    def close(self) -> None:
        pass


def receive(data: bytes, view: VehicleView | None = None) -> MavlinkLink:
    """``data`` through MavlinkLink's receiver loop, as if it came off the wire."""
    link = MavlinkLink("udpin:127.0.0.1:0", 57600, 245, 190, 1.0, view or VehicleView())
    link._connect = lambda: BytesConnection(data, link)  # type: ignore[method-assign]
    link._receive()
    return link


ENC = mav.MAVLink(None, srcSystem=1, srcComponent=1)
floats = st.floats(width=32)
int32 = st.integers(min_value=-(2**31), max_value=2**31 - 1)
uint8 = st.integers(min_value=0, max_value=255)
messages = st.one_of(
    st.builds(lambda t, a, b, c: mav.MAVLink_heartbeat_message(t, a, b, c, 4, 3), uint8, uint8, uint8,
              st.integers(min_value=0, max_value=2**32 - 1)),
    st.builds(lambda *v: mav.MAVLink_local_position_ned_message(0, *v), floats, floats, floats, floats, floats,
              floats),
    st.builds(lambda *v: mav.MAVLink_attitude_message(0, *v), floats, floats, floats, floats, floats, floats),
    st.builds(lambda lat, lon, alt, rel: mav.MAVLink_global_position_int_message(0, lat, lon, alt, rel, 0, 0, 0, 0),
              int32, int32, int32, int32),
    st.builds(lambda lat, lon, alt: mav.MAVLink_home_position_message(lat, lon, alt, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0),
              int32, int32, int32),
    st.builds(lambda s: mav.MAVLink_extended_sys_state_message(0, s), uint8),
    st.builds(lambda r: mav.MAVLink_battery_status_message(0, 0, 0, 0, [65535] * 10, -1, -1, -1, r),
              st.integers(min_value=-128, max_value=127)),
    st.builds(lambda text: mav.MAVLink_statustext_message(4, text), st.binary(max_size=50)),
    st.builds(lambda c, r: mav.MAVLink_command_ack_message(c, r), st.integers(min_value=0, max_value=65535), uint8),
)


def packed(msg: Any) -> bytes:
    try:
        return bytes(msg.pack(ENC))
    except (struct.error, TypeError, ValueError):  # a value pymavlink itself cannot send
        return b""


def check_view(view: VehicleView) -> None:
    state = view.vehicle_state(Frames((0.0, 0.0, 0.0), 0.0), 1.0)
    assert all(math.isfinite(v) for v in (*state.position_m, *state.velocity_mps, state.yaw_rad, state.battery_pct))
    assert view.flight_state() is not None


@given(st.binary(max_size=300))
@example(b"\xfe\x05garbage")
@example(b"\xfd" + bytes(30))
def test_random_mavlink_bytes_are_refused_and_the_receiver_goes_on(data: bytes) -> None:
    link = receive(data)
    check_view(link.view)


@given(st.lists(messages | st.binary(max_size=20), max_size=8), st.integers(min_value=0, max_value=255),
       st.integers(min_value=0, max_value=400))
def test_mavlink_messages_with_any_values_or_flipped_bytes_leave_the_view_finite(parts: list[Any], xor: int,
                                                                                at: int) -> None:
    data = bytearray(b"".join(p if isinstance(p, bytes) else packed(p) for p in parts))
    if data:
        data[at % len(data)] ^= xor
    link = receive(bytes(data))
    check_view(link.view)


def test_a_nan_position_is_refused_and_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    good = packed(mav.MAVLink_local_position_ned_message(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
    bad = packed(mav.MAVLink_local_position_ned_message(0, math.nan, 2.0, -3.0, 0.0, 0.0, 0.0))
    yaw = packed(mav.MAVLink_attitude_message(0, 0.0, 0.0, math.inf, 0.0, 0.0, 0.0))
    with caplog.at_level(logging.WARNING, "skyhand.mavlink"):
        link = receive(good + bad * 5 + yaw * 5)
    assert link.view.ned == (1.0, 2.0, -3.0) and link.view.heading is None
    lines = [r.getMessage() for r in caplog.records]
    assert sum("LOCAL_POSITION_NED not understood" in line for line in lines) == 1, lines
    assert sum("ATTITUDE not understood" in line for line in lines) == 1, lines


def test_a_stream_of_random_mavlink_bytes_is_logged_once_per_kind(caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(5)
    prefix = packed(mav.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))
    with caplog.at_level(logging.WARNING, "skyhand.mavlink"):
        for n in rng.integers(1, 300, 200):
            receive(b"\xfd" + rng.bytes(int(n)) + prefix[:-2] + rng.bytes(2))
    # Each receive is a new link (its own once-set), so count the kinds of line, not lines.
    kinds = {r.getMessage().split(":")[0] for r in caplog.records}
    assert len(kinds) <= 12, sorted(kinds)


# ------------------------------------------------------------------ H.264 datagrams
UNITS = encoded(4, (48, 64), gop=3)


@pytest.fixture(scope="module")
def decoder() -> NewestFrameDecoder:
    return NewestFrameDecoder(logging.getLogger("test.fuzz.h264"))


@given(st.lists(st.binary(max_size=DATAGRAM_BYTES + 10), max_size=4))
@example([b"\x00\x00\x01\x65" + bytes(50)])
@example([b"\x00\x00\x00\x01\x67\xff\xff\xff"])
def test_random_datagrams_never_raise(decoder: NewestFrameDecoder, datagrams: list[bytes]) -> None:
    for data in datagrams:
        assert isinstance(decoder.feed(data, 1), bool)
    taken = decoder.take()
    assert taken is None or taken[0].width > 0


@given(st.integers(min_value=0, max_value=len(UNITS) - 1), st.integers(min_value=0, max_value=2000),
       st.binary(min_size=1, max_size=6), st.floats(min_value=0.0, max_value=1.0))
def test_corrupted_or_truncated_video_never_raises(unit: int, at: int, junk: bytes, kept: float) -> None:
    decoder = NewestFrameDecoder(logging.getLogger("test.fuzz.h264"))
    data = bytearray(UNITS[unit])
    at %= len(data)
    data[at:at + len(junk)] = junk
    for part in (UNITS[0], bytes(data[:max(1, int(len(data) * kept))]), *UNITS[1:]):
        assert isinstance(decoder.feed(part, 1), bool)


def test_undecodable_video_is_logged_once(caplog: pytest.LogCaptureFixture) -> None:
    decoder = NewestFrameDecoder(logging.getLogger("test.fuzz.h264"))
    rng = np.random.default_rng(11)
    with caplog.at_level(logging.WARNING, "test.fuzz.h264"):
        for n in rng.integers(8, 400, 100):
            decoder.feed(b"\x00\x00\x01\x65" + rng.bytes(int(n)), 1)
        for unit in UNITS:  # a good stream afterwards still decodes
            decoder.feed(unit, 2)
    assert decoder.errors > 0 and decoder.decoded > 0
    assert len(caplog.records) == 1, [r.getMessage() for r in caplog.records]
