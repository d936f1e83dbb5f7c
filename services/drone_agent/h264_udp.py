"""H.264 video over UDP, as a Tello sends it to port 11111 and Gazebo's camera plugin to udp 5600 for a SITL:
datagrams parsed and decoded by PyAV on a thread of their own, the newest frame kept.

Only the newest decoded frame is kept: a frame the agent has not read by the time the next one is decoded is
dropped, never queued (stale video is what people meet most with drone video tools). A frame's capture time is the
one an emulator writes into an SEI user-data-unregistered NAL before each frame (:func:`capture_sei`), and where
there is none (a real camera) the arrival time of the frame's first datagram.

A camera setting names such a stream as ``h264-udp://HOST:PORT`` (:func:`parse_h264_udp`): the receiver binds
HOST:PORT, where the sender sends to.
"""

from __future__ import annotations

import logging
import socket
import time
from urllib.parse import urlsplit

import av
import numpy as np

from services.drone_agent.camera_thread import ThreadedCamera
from services.drone_agent.vehicle import CameraImage
from shared.latest import Latest

log = logging.getLogger("skyhand.h264")

SCHEME = "h264-udp"
# Ours, with no zero byte, so that no emulation-prevention byte ever lands inside it.
CAPTURE_SEI_UUID = bytes.fromhex("5b1e7a4d9c3f4e21a8b6d2e7f1c94a3b")
_START = b"\x00\x00\x00\x01"
_SEI_HEAD = b"\x06\x05\x18"  # NAL type 6 (SEI), payload type 5 (user data unregistered), 24 bytes
# A Tello cuts each frame into datagrams of this size; a shorter one ends the frame, so the parser is flushed there
# rather than holding the frame until the next one starts (a whole frame period of delay).
DATAGRAM_BYTES = 1460
MAX_DATAGRAM = 65535  # a sender other than a Tello may send a whole access unit in one datagram


def _escape(rbsp: bytes) -> bytes:
    """Emulation prevention: no 00 00 0x (x ≤ 3) inside a NAL unit."""
    out = bytearray()
    zeros = 0
    for byte in rbsp:
        if zeros >= 2 and byte <= 3:
            out.append(3)
            zeros = 0
        out.append(byte)
        zeros = zeros + 1 if byte == 0 else 0
    return bytes(out)


def _unescape(data: bytes) -> bytes:
    return data.replace(b"\x00\x00\x03", b"\x00\x00")


def capture_sei(capture_ns: int) -> bytes:
    """The SEI NAL unit (with its start code) that carries ``capture_ns``."""
    return _START + _SEI_HEAD[:1] + _escape(_SEI_HEAD[1:] + CAPTURE_SEI_UUID + capture_ns.to_bytes(8, "big") + b"\x80")


def insert_capture_sei(access_unit: bytes, capture_ns: int) -> bytes:
    """``access_unit`` (Annex B) with the capture SEI before its first slice, after any SPS/PPS."""
    at = 0
    while True:
        at = access_unit.find(b"\x00\x00\x01", at)
        if at < 0 or at + 3 >= len(access_unit):
            return capture_sei(capture_ns) + access_unit
        if access_unit[at + 3] & 0x1F in (1, 5):
            start = at - 1 if at > 0 and access_unit[at - 1] == 0 else at
            return access_unit[:start] + capture_sei(capture_ns) + access_unit[start:]
        at += 3


def read_capture_ns(access_unit: bytes) -> int | None:
    """The capture time in the access unit's capture SEI, or None when it has none."""
    at = access_unit.find(b"\x00\x00\x01" + _SEI_HEAD + CAPTURE_SEI_UUID)
    if at < 0:
        return None
    start = at + 3 + len(_SEI_HEAD) + len(CAPTURE_SEI_UUID)
    payload = _unescape(access_unit[start:start + 16])
    return int.from_bytes(payload[:8], "big") if len(payload) >= 8 else None


def parse_h264_udp(source: str) -> tuple[str, int] | None:
    """The HOST and PORT of ``h264-udp://HOST:PORT`` (``[::1]`` for IPv6), None for a source of another kind;
    ValueError for this kind without a port."""
    if not source.startswith(f"{SCHEME}://"):
        return None
    parts = urlsplit(source)
    try:
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"{source!r}: {exc}") from None
    if port is None or not parts.hostname or parts.path not in ("", "/"):
        raise ValueError(f"{source!r} is not {SCHEME}://HOST:PORT")
    return parts.hostname, port


class NewestFrameDecoder:
    """Datagrams in, the newest decoded frame out: ``feed`` from one thread, while another may ``take`` (or wait
    for) the newest frame."""

    def __init__(self, logger: logging.Logger | None = None) -> None:
        self._codec = av.CodecContext.create("h264", "r")
        self._log = logger or log
        self.newest = Latest[tuple[av.VideoFrame, int]]()  # a frame and its capture time
        self.decoded = 0
        self.errors = 0
        self._first_arrival_ns: int | None = None
        self._warned = False

    def feed(self, datagram: bytes, arrival_ns: int) -> bool:
        """Parses and decodes ``datagram``; whether a new frame came out of it."""
        if self._first_arrival_ns is None:
            self._first_arrival_ns = arrival_ns
        try:
            packets = self._codec.parse(datagram)
            if len(datagram) < DATAGRAM_BYTES:
                packets += self._codec.parse(b"")
        except av.error.FFmpegError as exc:
            self._bad(f"unparsable video datagram ({len(datagram)} bytes): {exc}")
            return False
        except OverflowError as exc:
            # PyAV's parse turns a negative size from FFmpeg's parser on some garbage into an OverflowError; the
            # parser's state is then unknown, so a fresh one waits for the next keyframe.
            self._bad(f"unparsable video datagram ({len(datagram)} bytes): {exc}")
            self._codec = av.CodecContext.create("h264", "r")
            return False
        fresh = False
        for packet in packets:
            arrived, self._first_arrival_ns = self._first_arrival_ns or arrival_ns, arrival_ns
            stamped = read_capture_ns(bytes(packet))
            try:
                frames = self._codec.decode(packet)
            except av.error.FFmpegError as exc:  # a lost or truncated datagram: wait for the next keyframe
                self._bad(f"undecodable video packet ({packet.size} bytes): {exc}")
                continue
            for frame in frames:
                self.newest.set((frame, stamped if stamped is not None else arrived))
                self.decoded += 1
                fresh = True
        return fresh

    @property
    def dropped(self) -> int:
        """Decoded frames replaced before anyone read them."""
        return self.newest.overwritten

    def take(self) -> tuple[av.VideoFrame, int] | None:
        """The newest frame and its capture time, once."""
        return self.newest.take(0.0)

    def _bad(self, what: str) -> None:
        self.errors += 1
        if not self._warned:
            self._warned = True
            self._log.warning("%s; the decoder resyncs at the next keyframe (said once)", what)


class H264UdpCamera(ThreadedCamera[tuple[av.VideoFrame, int]]):
    """A Camera fed by H.264 datagrams on ``bind:port``: a receiver thread; ``read()`` gives the newest frame once."""

    def __init__(self, bind: str, port: int, hfov_deg: float, logger: logging.Logger | None = None) -> None:
        self.bind, self.port = bind, port
        self._decoder = NewestFrameDecoder(logger)
        super().__init__(hfov_deg, self._decoder.newest)
        self._sock: socket.socket | None = None

    @property
    def decoder(self) -> NewestFrameDecoder:
        return self._decoder

    def start(self) -> None:
        if self._thread is not None:
            return
        family = socket.AF_INET6 if ":" in self.bind else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        sock.bind((self.bind, self.port))
        sock.settimeout(0.2)
        self._sock = sock
        self._stop.clear()
        self._start_thread(self._receive, f"h264-udp-{self.port}")

    def close(self) -> None:
        super().close()
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _image(self, item: tuple[av.VideoFrame, int]) -> CameraImage:
        frame, capture_ns = item
        bgr: np.ndarray = frame.to_ndarray(format="bgr24")
        return CameraImage(bgr=bgr, capture_ns=capture_ns)

    def _receive(self) -> None:
        assert self._sock is not None
        sock = self._sock
        while not self._stop.is_set():
            try:
                datagram = sock.recv(MAX_DATAGRAM)
            except TimeoutError:
                continue
            except OSError:
                return
            self._decoder.feed(datagram, time.time_ns())
