"""How far the operator is, from the size of their hand in the frame (a pinhole camera: d = f·L / length_px).

Why: recognition fades with distance (docs/numbers.md, long range), so the commander must know when a move would
take the drone past the range at which the operator can still be understood. The hand is what the pipeline
measures anyway; its real length is the range protocol's: 0.19 m wrist to finger tips for an open hand, 0.10 m
for a fist.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the range protocol (offline/evaluate.py) takes the hand sizes from here without loading MediaPipe
    from services.vision_worker.pipeline import HandResult

HAND_LENGTH_M = 0.19
FIST_LENGTH_M = 0.10
# The pipeline's box runs through the landmarks (tips and wrist centres), a little inside the hand's outline:
# measured on the shared scenes, its longer side is 0.82 of the labelled box's height (0.81–0.85 from 1 to 10 m).
# (The simulator's landmark templates span the whole length, so with them the estimate reads about 20 % long.)
LANDMARK_BOX_FRACTION = 0.82


def focal_px(width_px: int, hfov_deg: float) -> float:
    if width_px <= 0 or not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"need a positive width and 0 < hfov < 180°, got {width_px} px, {hfov_deg}°")
    return (width_px / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def hand_distance_m(hand: HandResult, width_px: int, hfov_deg: float, *, as_open_hand: bool = False) -> float | None:
    """Distance of a hand from the camera, or None when its box is degenerate.

    `as_open_hand`: the distance as if the hand were an open one (0.19 m) whatever it was read as. That is the
    farthest the operator can be: a hand misread as a fist (0.10 m) would otherwise put them at about half their
    distance, and a rule that trusts the operator to be near must not be fooled by that.
    """
    length_px = max(hand.box_px[2], hand.box_px[3]) / LANDMARK_BOX_FRACTION
    if length_px <= 1.0:
        return None
    real = FIST_LENGTH_M if hand.gesture == "fist" and not as_open_hand else HAND_LENGTH_M
    return focal_px(width_px, hfov_deg) * real / length_px
