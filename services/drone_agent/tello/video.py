"""The Tello's H.264 video: UDP datagrams on the video port (11111), received and decoded as any H.264 UDP stream
is (:mod:`services.drone_agent.h264_udp`: the newest frame only, the capture time from the emulator's SEI or the
arrival of the frame's first datagram)."""

from __future__ import annotations

import logging

from services.drone_agent.h264_udp import (
    CAPTURE_SEI_UUID,
    DATAGRAM_BYTES,
    MAX_DATAGRAM,
    H264UdpCamera,
    NewestFrameDecoder,
    capture_sei,
    insert_capture_sei,
    read_capture_ns,
)

__all__ = ["CAPTURE_SEI_UUID", "DATAGRAM_BYTES", "MAX_DATAGRAM", "TELLO_HFOV_DEG", "NewestFrameDecoder",
           "TelloVideo", "capture_sei", "insert_capture_sei", "read_capture_ns"]

log = logging.getLogger("skyhand.tello.video")

TELLO_HFOV_DEG = 82.6


class TelloVideo(H264UdpCamera):
    """The Camera of a Tello: the video port bound on ``bind``; ``read()`` gives the newest frame once."""

    def __init__(self, bind: str, port: int) -> None:
        super().__init__(bind, port, TELLO_HFOV_DEG, logger=log)
