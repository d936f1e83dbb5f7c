import pytest

from services.vision_worker.pipeline import HandResult
from services.vision_worker.ranging import LANDMARK_BOX_FRACTION, focal_px, hand_distance_m


def hand(gesture: str, side_px: float) -> HandResult:
    return HandResult(landmarks=[], handedness="Right", handedness_score=1.0, box_px=(600.0, 300.0, side_px * 0.6,
                      side_px), gesture=gesture, score=0.95)


def test_distance_from_the_hand_size_and_the_farthest_the_operator_can_be():
    f = focal_px(1280, 82.6)
    side = 0.19 * f / 5.0 * LANDMARK_BOX_FRACTION  # an open hand 5 m away
    assert hand_distance_m(hand("open_palm", side), 1280, 82.6) == pytest.approx(5.0)
    assert hand_distance_m(hand("open_palm", side), 1280, 82.6, as_open_hand=True) == pytest.approx(5.0)
    # The same pixels read as a fist (0.10 m) put the operator at about half that; as an open hand they do not.
    assert hand_distance_m(hand("fist", side), 1280, 82.6) == pytest.approx(5.0 * 0.10 / 0.19)
    assert hand_distance_m(hand("fist", side), 1280, 82.6, as_open_hand=True) == pytest.approx(5.0)
    assert hand_distance_m(hand("fist", 0.5), 1280, 82.6) is None
