"""Keeps following a hand after the palm detector loses it: an OpenCV correlation-filter tracker (CSRT).

Why: as the drone flies away the hand shrinks below what the palm detector can find (about 20 px), yet its pixels
still say which gesture it is (the appearance classifier reads 14 px hands). A visual tracker started on the last
box the detector gave keeps the box on the hand for a while, so the appearance classifier has something to read;
CSRT estimates scale too, which matters while the hand keeps shrinking. The track is given up after `max_frames`
or when the tracker reports a loss, and any detection takes over again at once.
"""

from __future__ import annotations

import cv2
import numpy as np

from services.vision_worker import roi

# The tracker follows the hand with its surroundings (forearm, head, shoulder): a 15 px patch alone has too little
# texture, and CSRT's scale estimate only follows a receding hand when the patch is several hands wide (measured on
# the simulated flight away from the operator: at 10 m the box is 19 px for a 14 px hand with 4x context, 15 px
# with 6x, 26 px with 2x).
CONTEXT = 6.0
MIN_SIDE_PX = 24.0
# CSRT's cost grows with the patch's size in pixels (about 25 ms for 84 px and 60 ms for 270 px on one core of the
# edge machine), so the frame is scaled for each track so that the patch is at most this side.
TRACK_PATCH_PX = 96.0


class VisualTracker:
    def __init__(self, max_frames: int = 150) -> None:
        if max_frames < 1:
            raise ValueError("max_frames must be at least 1")
        self.max_frames = max_frames
        self._tracker: cv2.Tracker | None = None
        self._frames = 0
        self._ratio = 1.0  # tracked side / hand side
        self._scale = 1.0  # the tracker's image / the frame

    @property
    def active(self) -> bool:
        return self._tracker is not None

    def start(self, rgb: np.ndarray, hand: roi.Box) -> None:
        side = max(CONTEXT * hand.side, MIN_SIDE_PX)
        self._ratio = side / max(hand.w, hand.h, 1e-6)
        self._scale = k = min(1.0, TRACK_PATCH_PX / side)
        x, y = hand.cx - side / 2.0, hand.cy - side / 2.0
        # CSRT's defaults but for the colour segmentation of the patch, which costs about 8 ms an update and changed
        # nothing on the range protocol; fewer scales or ADMM iterations halve the cost but lose a receding hand's
        # scale.
        # CSRT comes with opencv-contrib (mediapipe's dependency), which OpenCV's type stubs do not describe.
        params = cv2.TrackerCSRT_Params()  # type: ignore[attr-defined]
        params.use_segmentation = False
        tracker = cv2.TrackerCSRT_create(params)  # type: ignore[attr-defined]
        tracker.init(self._shrink(rgb), (round(x * k), round(y * k), round(side * k), round(side * k)))
        self._tracker, self._frames = tracker, 0

    def update(self, rgb: np.ndarray) -> roi.Box | None:
        """The hand's box on this frame, or None (and the track stopped) when it is lost or has run too long."""
        if self._tracker is None:
            return None
        self._frames += 1
        ok, box = self._tracker.update(self._shrink(rgb))
        x, y, w, h = (v / self._scale for v in box)
        if not ok or w <= 0 or h <= 0 or self._frames > self.max_frames:
            self.stop()
            return None
        side = max(w, h) / self._ratio
        cx, cy = x + w / 2.0, y + h / 2.0
        return roi.Box(cx - side / 2.0, cy - side / 2.0, side, side)

    def _shrink(self, rgb: np.ndarray) -> np.ndarray:
        if self._scale >= 1.0:
            return rgb
        # Linear, not area, interpolation: area costs 4-12 ms on a 720p frame at a factor that is not 1/n (1.3-1.8 ms
        # for linear) and read the range protocol's hands no differently.
        return cv2.resize(rgb, None, fx=self._scale, fy=self._scale, interpolation=cv2.INTER_LINEAR)

    def stop(self) -> None:
        self._tracker, self._frames = None, 0
