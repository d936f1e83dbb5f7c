"""Fuzzing the vision worker's frame decode path (services/vision_worker/worker.py, pipeline.py): garbage, truncated
JPEGs, JPEG headers that declare a size no camera has, frames whose size is zero or negative, and landmark lists
that are not 21 finite points. Each is rejected (the worker's ``reject``, which the service logs once per reason)
or read as an image without a hand; nothing else comes out, and no gesture a command could come from."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from services.vision_worker.pipeline import MAX_FRAME_PIXELS, MAX_FRAME_SIDE, jpeg_size
from shared.codec import DropLog
from shared.config import models_dir
from shared.messages import Frame, Gesture, now_ns
from shared.vocabulary import NO_HAND

if not (models_dir() / "hand_landmarker.task").is_file():
    pytest.skip("models/hand_landmarker.task missing: run `make models`", allow_module_level=True)

from services.vision_worker.pipeline import HandPipeline
from services.vision_worker.sharding import ShardPlan
from services.vision_worker.worker import RecognitionWorker

W, H = 64, 48
RING = [(32 + 10 * math.cos(a), 24 + 10 * math.sin(a)) for a in np.linspace(0, 2 * math.pi, 21)]


def plain_jpeg(width: int = W, height: int = H, grey: int = 120) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((height, width, 3), grey, np.uint8))
    assert ok
    return buf.tobytes()


def with_declared_size(jpeg: bytes, width: int, height: int) -> bytes:
    """``jpeg`` with its start-of-frame header claiming ``width`` x ``height``."""
    at = jpeg.find(b"\xff\xc0")
    assert at > 0
    return jpeg[:at + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + jpeg[at + 9:]


class Rig:
    def __init__(self, pipeline: HandPipeline) -> None:
        self.rejected: list[str] = []
        self.worker = RecognitionWorker(pipeline, "w1", ShardPlan("w1"), max_frame_age_s=5.0,
                                        reject=self.rejected.append)

    def read(self, *, jpeg: bytes = b"", width: int = W, height: int = H,
             landmarks: list[tuple[float, float]] | None = None) -> Gesture | None:
        """The worker's answer to one frame, checked against its contract: a gesture or one rejection."""
        stamp = now_ns()
        frame = Frame(drone="sky1", seq=1, stamp_ns=stamp, width=width, height=height, jpeg=jpeg,
                      publish_ns=stamp, landmarks_px=landmarks)
        before = len(self.rejected)
        gesture = self.worker.on_frame(frame, now_ns())
        if gesture is None:
            assert len(self.rejected) == before + 1 and self.rejected[-1]
        else:
            assert len(self.rejected) == before
        return gesture


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    with HandPipeline.composed(roi_tracking=False) as pipe:
        yield Rig(pipe)


def no_hand(gesture: Gesture | None) -> bool:
    return gesture is None or (gesture.gesture == NO_HAND and not gesture.hands)


@given(st.binary(max_size=300))
@example(b"")
@example(b"\xff\xd8")
@example(b"\xff\xd8\xff\xc0\x00\x11")
def test_garbage_is_rejected(rig: Rig, data: bytes) -> None:
    assert rig.read(jpeg=data) is None


@given(st.integers(min_value=16, max_value=160), st.integers(min_value=16, max_value=120),
       st.integers(min_value=0, max_value=255), st.floats(min_value=0.0, max_value=1.0))
def test_a_truncated_jpeg_is_rejected_or_read_without_a_hand(rig: Rig, width: int, height: int, grey: int,
                                                             kept: float) -> None:
    jpeg = plain_jpeg(width, height, grey)
    assert no_hand(rig.read(jpeg=jpeg[:int(len(jpeg) * kept)], width=width, height=height))


@given(st.binary(min_size=1, max_size=8), st.integers(min_value=0, max_value=600))
@example(b"\x9c\x66", 165)  # the width becomes 40038 px: MediaPipe aborted the whole process on it
def test_a_jpeg_with_bytes_overwritten_is_rejected_or_read_without_a_hand(rig: Rig, junk: bytes, at: int) -> None:
    jpeg = bytearray(plain_jpeg())
    at %= len(jpeg)
    jpeg[at:at + len(junk)] = junk
    assert no_hand(rig.read(jpeg=bytes(jpeg)))


# Sides a worker decodes (small, so the test stays fast) and sides it must refuse undecoded.
sides = st.integers(min_value=0, max_value=400) | st.integers(min_value=MAX_FRAME_SIDE - 1, max_value=65535)


@given(sides, sides)
@example(65535, 65535)
@example(16384, 16384)
@example(0, 48)
@example(40038, 48)  # found by the byte-overwriting test below: MediaPipe aborted the process (OpenCV's remap)
def test_a_jpeg_declaring_a_size_no_camera_has_is_rejected_before_it_is_decoded(rig: Rig, width: int,
                                                                                height: int) -> None:
    jpeg = with_declared_size(plain_jpeg(), width, height)
    assert jpeg_size(jpeg) == (width, height)
    t0 = time.perf_counter()
    gesture = rig.read(jpeg=jpeg)
    if width * height > MAX_FRAME_PIXELS or max(width, height) > MAX_FRAME_SIDE or 0 in (width, height):
        assert gesture is None and "declaring" in rig.rejected[-1]
        # Unchecked, imdecode allocates the declared image first: 16384 x 16384 took seconds and 800 MB.
        assert time.perf_counter() - t0 < 0.5
    else:
        assert no_hand(gesture)


@given(st.integers(min_value=-(2**31), max_value=2**31), st.integers(min_value=-(2**31), max_value=2**31))
@example(0, 0)
@example(-5, 48)
def test_a_frame_of_any_declared_size_is_read_or_rejected(rig: Rig, width: int, height: int) -> None:
    gesture = rig.read(landmarks=RING, width=width, height=height)
    if width <= 0 or height <= 0:
        assert gesture is None
    else:
        assert gesture is not None


coordinates = st.floats(allow_nan=True, allow_infinity=True, width=64)


@given(st.lists(st.tuples(coordinates, coordinates), max_size=30))
@example([(math.nan, 0.0)] * 21)
@example([(math.inf, 0.0)] * 21)
@example([(1.0, 2.0)] * 3)
def test_landmarks_that_are_not_21_finite_points_are_rejected(rig: Rig, points: list[tuple[float, float]]) -> None:
    gesture = rig.read(landmarks=points)
    good = len(points) == 21 and all(math.isfinite(v) for p in points for v in p)
    if not points:
        assert no_hand(gesture)
    elif not good:
        assert gesture is None
    else:
        assert gesture is not None


def test_jpeg_size_reads_the_frame_header() -> None:
    assert jpeg_size(plain_jpeg(64, 48)) == (64, 48)
    assert jpeg_size(b"") is None
    assert jpeg_size(b"\x89PNG\r\n") is None
    assert jpeg_size(plain_jpeg()[:20]) is None


def test_a_stream_of_bad_frames_is_logged_once_per_kind(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    """The worker's service hands each rejection to the bus's DropLog (services/vision_worker/main.py)."""
    drops = DropLog(logging.getLogger("skyhand.vision_worker"))
    worker = RecognitionWorker(rig.worker.pipeline, "w1", ShardPlan("w1"), max_frame_age_s=5.0,
                               reject=lambda reason: drops.drop("sky1/camera/jpeg", reason))
    rng = np.random.default_rng(7)
    good = plain_jpeg()
    frames = [rng.bytes(int(n)) for n in rng.integers(0, 400, 60)]
    frames += [good[:int(n)] for n in rng.integers(0, 200, 20)]
    frames += [with_declared_size(good, int(w), 48) for w in rng.integers(MAX_FRAME_SIDE + 1, 65535, 20)]
    with caplog.at_level(logging.WARNING, "skyhand.vision_worker"):
        for data in frames:
            stamp = now_ns()
            frame = Frame(drone="sky1", seq=1, stamp_ns=stamp, width=W, height=H, jpeg=data, publish_ns=stamp)
            assert worker.on_frame(frame, now_ns()) is None
    lines = [r.getMessage() for r in caplog.records]
    assert drops.total == len(frames)
    assert 2 <= len(lines) <= 4, lines  # no header, over the size limit (and undecodable, where a header survived)
