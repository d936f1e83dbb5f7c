"""Two views of a hand: the view alternates frame by frame and each hand's reading pools with the other view's."""

from __future__ import annotations

import numpy as np
import pytest

from services.vision_worker.roi import Box
from services.vision_worker.views import ViewPooler, ViewReading, same_hand

HAND = Box(100.0, 100.0, 40.0, 60.0)
P_UP = np.array([0.8, 0.2])
P_MIRROR = np.array([0.2, 0.8])


def test_the_view_alternates_only_while_a_near_hand_is_in_view() -> None:
    views = ViewPooler(min_side=48.0)
    small = Box(100.0, 100.0, 20.0, 30.0)

    def frame(box: Box | None) -> bool:
        mirrored = views.next_view()
        views.pool([ViewReading(box, P_UP, mirrored)] if box is not None else [])
        return mirrored

    assert [frame(HAND) for _ in range(5)] == [False, True, False, True, False]
    # the frame after a near hand seen as taken is mirrored; with only a small hand in view, as taken
    assert [frame(small) for _ in range(3)] == [True, False, False]
    assert [frame(None), frame(HAND), frame(HAND)] == [False, False, True]
    frame(HAND)
    views.reset()
    assert views.next_view() is False  # a reset forgets the hand


def test_a_reading_pools_with_the_other_view_of_the_same_hand_on_the_frame_before() -> None:
    views = ViewPooler()
    first = views.pool([ViewReading(HAND, P_MIRROR, mirrored=True)])
    np.testing.assert_allclose(first[0].probabilities, P_MIRROR)  # nothing before it: as it is
    moved = Box(106.0, 96.0, 42.0, 58.0)
    second = views.pool([ViewReading(moved, P_UP, mirrored=False)])
    np.testing.assert_allclose(second[0].probabilities, [0.5, 0.5])
    assert second[0].box == moved and second[0].mirrored is False  # the pooled reading is this frame's hand
    # the pool uses the raw readings of the frame before, not pooled ones
    third = views.pool([ViewReading(HAND, P_MIRROR, mirrored=True)])
    np.testing.assert_allclose(third[0].probabilities, [0.5, 0.5])


def test_no_pooling_within_one_view_across_a_frame_without_the_hand_or_with_another_hand() -> None:
    views = ViewPooler()
    views.pool([ViewReading(HAND, P_MIRROR, mirrored=True)])
    np.testing.assert_allclose(views.pool([ViewReading(HAND, P_UP, mirrored=True)])[0].probabilities, P_UP)  # same view
    views.pool([])  # the hand was not found on this frame
    np.testing.assert_allclose(views.pool([ViewReading(HAND, P_MIRROR, mirrored=False)])[0].probabilities, P_MIRROR)
    far = Box(400.0, 100.0, 40.0, 60.0)
    np.testing.assert_allclose(views.pool([ViewReading(far, P_UP, mirrored=True)])[0].probabilities, P_UP)
    views.reset()
    np.testing.assert_allclose(views.pool([ViewReading(HAND, P_UP, mirrored=False)])[0].probabilities, P_UP)


def test_appearance_readings_pool_where_both_views_have_one() -> None:
    views = ViewPooler()
    app_a, app_b = np.array([0.9, 0.1]), np.array([0.3, 0.7])
    views.pool([ViewReading(HAND, P_MIRROR, mirrored=True, appearance=app_a)])
    both = views.pool([ViewReading(HAND, P_UP, mirrored=False, appearance=app_b)])[0]
    np.testing.assert_allclose(both.appearance, [0.6, 0.4])
    np.testing.assert_allclose(both.probabilities, [0.5, 0.5])
    # the frame before had no appearance reading (e.g. the hand was not checked): this frame's stands alone
    one = views.pool([ViewReading(HAND, P_MIRROR, mirrored=True, appearance=None)])[0]
    assert one.appearance is None
    again = views.pool([ViewReading(HAND, P_UP, mirrored=False, appearance=app_b)])[0]
    np.testing.assert_allclose(again.appearance, app_b)
    np.testing.assert_allclose(again.probabilities, [0.5, 0.5])


def test_readings_can_pool_unless_no_frame_next_to_this_one_is_read_in_the_other_view() -> None:
    views = ViewPooler(min_side=48.0)
    small = Box(100.0, 100.0, 20.0, 30.0)
    assert views.next_view() is False
    assert views.can_pool([small]) is False  # as taken, after as taken, no near hand: the next frame is as taken too
    near = HAND  # 60 px tall
    assert views.can_pool([near]) is True  # the next frame is read mirrored
    views.pool([ViewReading(near, P_UP, mirrored=False)])
    assert views.next_view() is True
    assert views.can_pool([small]) is True  # mirrored: the next frame is read as taken
    views.pool([ViewReading(near, P_MIRROR, mirrored=True)])
    assert views.next_view() is False
    assert views.can_pool([small]) is True  # the frame before was read mirrored: this one pools with it


@pytest.mark.parametrize(("other", "same"), [
    (Box(115.0, 110.0, 40.0, 60.0), True),   # moved a quarter of a hand
    (Box(135.0, 100.0, 40.0, 60.0), False),  # moved more than half a hand
    (Box(100.0, 100.0, 20.0, 30.0), False),  # half the size: another, farther hand
])
def test_same_hand(other: Box, same: bool) -> None:
    assert same_hand(HAND, other) is same
    assert same_hand(other, HAND) is same
