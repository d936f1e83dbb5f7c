"""The followers of a tracking window: which VIDEO-mode landmarker reads each frame (a fake landmarker here)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from mediapipe import Image, ImageFormat

from services.vision_worker.window_landmarks import WindowLandmarkers


@dataclass
class FakeResult:
    hand_landmarks: list


@dataclass
class FakeLandmarker:
    """Finds a hand in any image larger than 32 px; records its calls (image side, timestamp)."""

    calls: list[tuple[int, int]] = field(default_factory=list)
    closed: bool = False

    def detect_for_video(self, image: Image, timestamp_ms: int) -> FakeResult:
        if self.calls and timestamp_ms <= self.calls[-1][1]:
            raise ValueError("Input timestamp must be monotonically increasing.")
        side = image.width
        self.calls.append((side, timestamp_ms))
        return FakeResult(hand_landmarks=[[0]] if side > 32 else [])

    def close(self) -> None:
        self.closed = True


def _image(side: int = 64) -> Image:
    return Image(image_format=ImageFormat.SRGB, data=np.zeros((side, side, 3), dtype=np.uint8))


def _followers() -> tuple[WindowLandmarkers, list[FakeLandmarker]]:
    made: list[FakeLandmarker] = []

    def make() -> FakeLandmarker:
        made.append(FakeLandmarker())
        return made[-1]

    return WindowLandmarkers(make, size=2), made  # type: ignore[arg-type]


def test_one_follower_reads_a_window_while_it_stays_and_the_spare_takes_a_new_window():
    followers, made = _followers()
    assert len(made) == 2 and not any(lm.calls for lm in made)  # made up front, not on the first frame
    for _ in range(3):
        assert followers.detect(_image(), window=1).hand_landmarks
    assert len(made[0].calls) == 3 and not made[1].calls and followers.followed == 2
    # The window moved: the first landmarker still holds the old window's hand, so the spare starts the new one.
    followers.detect(_image(), window=2)
    assert len(made[1].calls) == 1 and len(made[0].calls) == 3
    # Following in the new window is cheap, so the stale first landmarker is emptied on that frame (a blank image).
    followers.detect(_image(), window=2)
    assert made[0].calls[-1][0] == 32 and followers.emptied == 1
    # The window moves on: the emptied landmarker is free again.
    followers.detect(_image(), window=3)
    assert len(made[0].calls) == 5
    # Two moves in a row with both landmarkers holding old hands: one is emptied first, then reads.
    followers.detect(_image(), window=4)
    assert followers.emptied == 2 and len(made) == 2
    for lm in made:
        stamps = [t for _, t in lm.calls]
        assert stamps == sorted(set(stamps))  # VIDEO mode: strictly rising timestamps per landmarker


def test_a_lost_hand_frees_its_follower_and_forget_marks_every_held_hand_stale():
    followers, made = _followers()
    followers.detect(_image(), window=1)
    assert not followers.detect(_image(16), window=1).hand_landmarks  # lost: it holds no hand now
    followers.detect(_image(), window=2)
    assert len(made[0].calls) == 3 and not made[1].calls  # the same landmarker starts the new window: it held nothing
    followers.forget()
    followers.detect(_image(), window=2)
    assert len(made[1].calls) == 1  # after forget even the same generation is a new start, on the spare
    followers.close()
    assert all(lm.closed for lm in made)
    with pytest.raises(ValueError):
        WindowLandmarkers(lambda: FakeLandmarker(), size=0)  # type: ignore[arg-type, return-value]
