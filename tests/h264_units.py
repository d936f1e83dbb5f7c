"""Real H.264 for the tests that feed the video decoder: libx264 access units of random images, each with the
capture SEI the emulators write, and the datagrams a Tello cuts them into."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np

from services.drone_agent.h264_udp import DATAGRAM_BYTES, insert_capture_sei


def encoded(n: int, size: tuple[int, int], gop: int) -> list[bytes]:
    """``n`` frames of ``size`` (height, width) at 10 fps, a keyframe every ``gop``; frame i carries the capture time
    1_000_000 + i."""
    encoder = av.CodecContext.create("libx264", "w")
    encoder.width, encoder.height, encoder.pix_fmt = size[1], size[0], "yuv420p"
    encoder.time_base, encoder.framerate, encoder.gop_size = Fraction(1, 10), Fraction(10), gop
    encoder.options = {"preset": "ultrafast", "tune": "zerolatency"}
    encoder.open()
    rng = np.random.default_rng(0)
    units = []
    for i in range(n):
        image = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
        frame = av.VideoFrame.from_ndarray(image, format="bgr24").reformat(format="yuv420p")
        frame.pts = i
        units += [insert_capture_sei(bytes(p), 1_000_000 + i) for p in encoder.encode(frame)]
    return units


def datagrams(unit: bytes) -> list[bytes]:
    """``unit`` cut as a Tello sends it: full datagrams, then a shorter one that ends the frame."""
    return [unit[k:k + DATAGRAM_BYTES] for k in range(0, len(unit), DATAGRAM_BYTES)]
