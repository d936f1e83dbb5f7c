"""Follow a tracked hand in its window from frame to frame (MediaPipe's VIDEO mode), not re-detect it every frame.

In IMAGE mode the hand landmarker runs the palm detector on every call, then the landmark model. In VIDEO mode it
runs the palm detector only while it holds fewer hands than it was made for (`num_hands`), and otherwise takes the
hands' regions from the last frame's landmarks: on a tracking window that is about half the landmark stage's cost.
So a landmarker made for two hands that follows one saves nothing; the pipeline keeps one set of followers per
number of hands (`Followers`). Its first call on a new window gives
exactly what IMAGE mode gives (checked on the shared photos); later calls read the hand from where its landmarks
were, as MediaPipe does in video.

A VIDEO-mode landmarker keeps following in its own input's coordinates, so it must see one fixed window
(`roi.WindowAnchor`). When the window moves, the landmarker that followed the hand in the old one is of no use: it
would look for the hand where it was in the old window and lose it. So each view keeps two: the one following, and
a spare that holds no hand and can start on the new window straight away. A landmarker that still holds a hand of a
window that is gone is emptied with one call on a blank image (the palm detector, finding nothing), on a frame where
the following was cheap.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from mediapipe import Image, ImageFormat
from mediapipe.tasks.python.vision import HandLandmarker, HandLandmarkerResult

FRAME_STEP_MS = 33  # VIDEO mode wants rising timestamps; a 30 fps camera's steps
_BLANK = np.zeros((32, 32, 3), dtype=np.uint8)


@dataclass
class _Follower:
    landmarker: HandLandmarker
    clock_ms: int = 0
    window: int | None = None  # the window generation whose hand it holds; None: it holds no hand

    def detect(self, image: Image) -> HandLandmarkerResult:
        self.clock_ms += FRAME_STEP_MS
        return self.landmarker.detect_for_video(image, self.clock_ms)

    def empty(self) -> None:
        self.detect(Image(image_format=ImageFormat.SRGB, data=_BLANK))
        self.window = None


class WindowLandmarkers:
    """VIDEO-mode hand landmarkers for one view of one camera's tracking window.

    `detect(image, window)` reads the crop of window generation `window` (roi.WindowAnchor.generation): with the
    landmarker that already follows the hand in that window if there is one (cheap), else with one that holds no
    hand (a palm detection, as in IMAGE mode). All `size` landmarkers are made up front: making one costs about
    100 ms, which would otherwise fall on the frame that first needs it.
    """

    def __init__(self, make: Callable[[], HandLandmarker], size: int = 2) -> None:
        if size < 1:
            raise ValueError("size must be at least 1")
        self._followers = [_Follower(make()) for _ in range(size)]
        self.followed = 0  # calls answered by following (no palm detection), for tests and benchmarks
        self.emptied = 0

    def detect(self, image: Image, window: int) -> HandLandmarkerResult:
        follower = next((f for f in self._followers if f.window == window), None)
        following = follower is not None
        if follower is None:
            follower = self._free()
        result = follower.detect(image)
        follower.window = window if result.hand_landmarks else None
        if following:
            self.followed += 1
            self._empty_one_stale(window)
        return result

    def forget(self) -> None:
        """The track is gone (reset): every hand held is of an old window. Nothing is called now; a follower is
        emptied when next needed."""
        for f in self._followers:
            if f.window is not None:
                f.window = -1  # matches no generation

    def close(self) -> None:
        for f in self._followers:
            f.landmarker.close()
        self._followers = []

    def _free(self) -> _Follower:
        free = next((f for f in self._followers if f.window is None), None)
        if free is not None:
            return free
        # Every landmarker holds a hand of a window that is gone (the window moved on consecutive frames).
        oldest = self._followers[0]
        self._followers = [*self._followers[1:], oldest]
        oldest.empty()
        self.emptied += 1
        return oldest

    def _empty_one_stale(self, window: int) -> None:
        stale = next((f for f in self._followers if f.window is not None and f.window != window), None)
        if stale is not None:
            stale.empty()
            self.emptied += 1


class Followers:
    """The tracking window's followers: one set per view (a follower must see the hand the same way round on every
    frame it reads) and per number of hands followed.

    In VIDEO mode MediaPipe runs the palm detector on every frame on which it holds fewer hands than it was made for,
    so a landmarker made for two that follows one hand costs a full detection every frame: one tracked hand is
    followed by landmarkers made for one, more by landmarkers made for `num_hands`.
    """

    def __init__(self, make: Callable[[int], HandLandmarker], num_hands: int) -> None:
        self.num_hands = num_hands
        self._sets: dict[tuple[bool, int], WindowLandmarkers] = {
            (view, count): WindowLandmarkers(functools.partial(make, count))
            for view in (False, True) for count in {1, num_hands}}

    def detect(self, image: Image, *, mirrored: bool, tracked: int, window: int) -> HandLandmarkerResult:
        """Read the window of generation `window` in this view, with the followers for `tracked` hands."""
        return self._sets[(mirrored, 1 if tracked <= 1 else self.num_hands)].detect(image, window)

    @property
    def followed(self) -> int:
        return sum(s.followed for s in self._sets.values())

    @property
    def followed_by_hands(self) -> dict[int, int]:
        counts: dict[int, int] = {}
        for (_, hands), followers in self._sets.items():
            counts[hands] = counts.get(hands, 0) + followers.followed
        return counts

    def forget(self) -> None:
        for followers in self._sets.values():
            followers.forget()

    def close(self) -> None:
        for followers in self._sets.values():
            followers.close()

