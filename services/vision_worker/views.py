"""Two views of one hand: while a near hand is in view, frames are read alternately as taken and mirrored, and each
hand's reading is pooled with the other view's reading of it on the frame before.

MediaPipe's landmark model is not mirror-symmetric: the mirror image of a hand is a second, partly independent
look at it. Where it folds a call's little finger in on one view, it often finds it on the other. Averaging the
classifier's probabilities over both views (test-time augmentation) reads more commands right and fewer wrong; the
appearance check's readings of the hand's pixels, in the box each view's landmarks give, are averaged the same way.
It costs no extra landmark pass: the view alternates from frame to frame, and the other view comes from the
frame before (docs/numbers.md, "Recognition"). Only near hands: on small hands (under 48 px on the range protocol,
3-8 m) pooling the views read fewer commands right and made more false actions, so while no near hand is in view
every frame is read as taken.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from services.vision_worker import roi


@dataclass(frozen=True, slots=True)
class ViewReading:
    """One hand's classifier probabilities on one frame, and the view they were read in.

    `appearance` is the appearance classifier's reading of the hand's pixels (always from the frame as taken, in the
    box this view's landmarks give), where the pipeline checks commands by appearance; None elsewhere.
    """

    box: roi.Box
    probabilities: np.ndarray
    mirrored: bool
    appearance: np.ndarray | None = None


def same_hand(a: roi.Box, b: roi.Box) -> bool:
    """Boxes of one hand on consecutive frames: centres within half the larger box's side, sizes within 1.5x."""
    side = max(a.side, b.side)
    if min(a.side, b.side) * 1.5 < side:
        return False
    return abs(a.cx - b.cx) <= side / 2.0 and abs(a.cy - b.cy) <= side / 2.0


class ViewPooler:
    """Picks each frame's view and pools each hand's reading with the other view's, one frame back.

    A frame is read mirrored when the frame before was read as taken and had a hand of at least `min_side` px, so a
    near hand is seen as taken, mirrored, as taken, ...; with no such hand every frame is read as taken. Pure: the
    pipeline asks `next_view()` once per frame, mirrors what it hands to the landmarker accordingly, and passes every
    frame's readings through `pool()` (an empty list on a frame without a hand, so that a hand must be seen on
    consecutive frames to be pooled).
    """

    def __init__(self, min_side: float = 48.0) -> None:
        self.min_side = min_side
        self._previous: list[ViewReading] = []
        self._last_mirrored = False

    def reset(self) -> None:
        self._previous = []
        self._last_mirrored = False

    def next_view(self) -> bool:
        """Whether this frame is read mirrored; call once per frame, before its `pool()`."""
        mirrored = not self._last_mirrored and self._has_near_hand([r.box for r in self._previous])
        self._last_mirrored = mirrored
        return mirrored

    def can_pool(self, boxes: list[roi.Box]) -> bool:
        """Whether readings of this frame's hands can pool, with the frame before or the next: not on a frame read
        as taken after one read as taken and with no near hand, since the next frame is read as taken too. Lets the
        pipeline skip reading ahead what no frame will pool (call between `next_view()` and `pool()`)."""
        mirrored = self._last_mirrored
        return (mirrored or self._has_near_hand(boxes)
                or any(p.mirrored != mirrored for p in self._previous))

    def _has_near_hand(self, boxes: list[roi.Box]) -> bool:
        return any(b.side >= self.min_side for b in boxes)

    def pool(self, readings: list[ViewReading]) -> list[ViewReading]:
        """Each reading with its probabilities (and appearance, where both have one) averaged with the other view's
        reading of the same hand on the frame before, where there is one; otherwise as it is."""
        pooled: list[ViewReading] = []
        for reading in readings:
            partner = next((p for p in self._previous
                            if p.mirrored != reading.mirrored and same_hand(p.box, reading.box)), None)
            if partner is None:
                pooled.append(reading)
                continue
            appearance = reading.appearance
            if appearance is not None and partner.appearance is not None:
                appearance = (appearance + partner.appearance) / 2.0
            pooled.append(replace(reading, probabilities=(reading.probabilities + partner.probabilities) / 2.0,
                                  appearance=appearance))
        self._previous = list(readings)
        return pooled
