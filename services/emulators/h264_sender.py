"""The simulated camera as H.264 over UDP, for every emulator that has video: a Tello's stream to its client's port
11111, and the stream Gazebo's camera plugin sends a SITL's companion to udp 5600.

libx264 (PyAV) with a keyframe about every second, so a late joiner decodes quickly; each access unit carries its
capture time in an SEI (:func:`services.drone_agent.h264_udp.insert_capture_sei`) and goes out in datagrams of at
most 1460 bytes, as a Tello cuts them (the receiver ends a frame at a shorter one).
"""

from __future__ import annotations

import logging
import socket
import threading
from fractions import Fraction

import av
import numpy as np

from services.drone_agent.h264_udp import DATAGRAM_BYTES, insert_capture_sei
from services.emulators.world import EmulatedWorld

log = logging.getLogger("skyhand.emulator.video")


class H264Sender:
    """The world's newest camera image, encoded and sent to ``target`` while streaming is on (``stream(True)``).
    The socket is the caller's: a Tello sends from its command port, another emulator from a socket of its own."""

    def __init__(self, world: EmulatedWorld, sock: socket.socket, bitrate: int,
                 target: tuple[str, int] | None = None) -> None:
        self.world, self.sock, self.bitrate = world, sock, bitrate
        self.target = target
        self.frames_sent = 0
        self._on = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="emulator-h264", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stream(self, on: bool) -> None:
        (self._on.set if on else self._on.clear)()

    def close(self) -> None:
        self._stop.set()
        self._on.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def _encoder(self, width: int, height: int) -> av.VideoCodecContext:
        fps = max(1, round(self.world.settings.fps))
        codec = av.CodecContext.create("libx264", "w")
        assert isinstance(codec, av.VideoCodecContext)
        codec.width, codec.height, codec.pix_fmt = width, height, "yuv420p"
        codec.time_base = Fraction(1, fps)
        codec.framerate = Fraction(fps, 1)
        codec.gop_size = fps
        codec.bit_rate = self.bitrate
        codec.options = {"preset": "ultrafast", "tune": "zerolatency"}
        codec.open()
        return codec

    def _run(self) -> None:
        seq, codec, pts = 0, None, 0
        while not self._stop.is_set():
            self._on.wait()
            got = self.world.wait_image(seq, 0.5)
            if got is None or self._stop.is_set() or not self._on.is_set() or self.target is None:
                continue
            seq, image = got
            height, width = image.bgr.shape[:2]
            if codec is None:
                codec = self._encoder(width, height)
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image.bgr), format="bgr24").reformat(
                format="yuv420p")
            frame.pts, pts = pts, pts + 1
            for packet in codec.encode(frame):
                self._send(insert_capture_sei(bytes(packet), image.capture_ns))

    def _send(self, access_unit: bytes) -> None:
        target = self.target
        if target is None:
            return
        for at in range(0, len(access_unit), DATAGRAM_BYTES):
            try:
                self.sock.sendto(access_unit[at:at + DATAGRAM_BYTES], target)
            except OSError as exc:  # nobody listening yet (ICMP port unreachable): the next frame tries again
                log.debug("video datagram not sent: %s", exc)
                return
        self.frames_sent += 1
