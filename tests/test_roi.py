"""ROI window maths: size rule, clamping to the image, and mapping crop landmarks back to the frame."""

from __future__ import annotations

import numpy as np
import pytest

from services.vision_worker.roi import (
    Box,
    Window,
    box_from_points,
    crop_to_frame,
    frame_px_to_norm,
    roi_window,
    union_box,
)

SIZE = (1280, 720)


def test_window_is_three_times_the_box_and_centred() -> None:
    w = roi_window(Box(600, 300, 100, 140), SIZE)
    assert (w.w, w.h) == (420, 420)  # 3 × the longer side
    assert (w.x + w.w / 2, w.y + w.h / 2) == (650, 370)  # the box centre


def test_small_box_gets_min_side() -> None:
    w = roi_window(Box(640, 360, 20, 28), SIZE)
    assert (w.w, w.h) == (256, 256)
    assert w.x <= 640 and w.x + w.w >= 660 and w.y <= 360 and w.y + w.h >= 388


def test_clamped_at_the_corners_without_shrinking() -> None:
    top_left = roi_window(Box(2, 3, 40, 50), SIZE)
    assert (top_left.x, top_left.y, top_left.w) == (0, 0, 256)
    bottom_right = roi_window(Box(1250, 690, 28, 28), SIZE)
    assert (bottom_right.x + bottom_right.w, bottom_right.y + bottom_right.h) == SIZE
    assert bottom_right.w == 256


def test_larger_than_the_image_is_cut_to_the_short_side() -> None:
    w = roi_window(Box(500, 100, 300, 400), SIZE)  # wants 1200 px
    assert (w.w, w.h) == (720, 720) and w.y == 0
    assert 0 <= w.x <= 1280 - 720
    tiny = roi_window(Box(10, 10, 50, 50), (200, 150))
    assert (tiny.x, tiny.y, tiny.w, tiny.h) == (0, 0, 150, 150)


def test_window_always_inside_and_holds_the_box() -> None:
    rng = np.random.default_rng(3)
    for _ in range(500):
        bw, bh = rng.uniform(5, 200, 2)
        bx, by = rng.uniform(0, SIZE[0] - bw), rng.uniform(0, SIZE[1] - bh)
        w = roi_window(Box(bx, by, bw, bh), SIZE)
        assert w.w == w.h
        assert w.x >= 0 and w.y >= 0 and w.x + w.w <= SIZE[0] and w.y + w.h <= SIZE[1]
        assert w.x <= bx + 1 and w.y <= by + 1 and w.x + w.w >= bx + bw - 1 and w.y + w.h >= by + bh - 1


def test_scale_and_min_side_parameters() -> None:
    assert roi_window(Box(600, 300, 100, 100), SIZE, scale=2.0, min_side=64).w == 200
    assert roi_window(Box(600, 300, 10, 10), SIZE, scale=2.0, min_side=64).w == 64
    with pytest.raises(ValueError):
        roi_window(Box(0, 0, 10, 10), (0, 720))
    with pytest.raises(ValueError):
        roi_window(Box(0, 0, 10, 10), SIZE, scale=0)


def test_crop_to_frame_inverts_the_crop() -> None:
    rng = np.random.default_rng(11)
    window = Window(440, 160, 420, 420)
    frame_pts = np.column_stack([rng.uniform(440, 860, 21), rng.uniform(160, 580, 21), rng.uniform(-30, 30, 21)])
    in_crop = np.column_stack([(frame_pts[:, 0] - 440) / 420, (frame_pts[:, 1] - 160) / 420, frame_pts[:, 2] / 420])
    np.testing.assert_allclose(crop_to_frame(in_crop, window), frame_pts, atol=1e-9)
    # Two columns work too, and points MediaPipe puts just outside the crop map outside the window.
    out = crop_to_frame(np.array([[-0.1, 1.2]]), window)
    np.testing.assert_allclose(out, [[440 - 42, 160 + 504]])


def test_crop_selects_the_window_pixels() -> None:
    img = np.arange(720 * 1280, dtype=np.int64).reshape(720, 1280)
    w = Window(100, 50, 256, 256)
    crop = w.crop(img)
    assert crop.shape == (256, 256)
    assert crop[0, 0] == img[50, 100] and crop[-1, -1] == img[305, 355]


def test_box_union_and_normalisation() -> None:
    pts = np.array([[10.0, 20.0], [50.0, 5.0], [30.0, 60.0]])
    assert box_from_points(pts).as_tuple() == (10.0, 5.0, 40.0, 55.0)
    u = union_box([Box(0, 0, 10, 10), Box(100, 50, 20, 30)])
    assert u.as_tuple() == (0, 0, 120, 80)
    with pytest.raises(ValueError):
        union_box([])
    with pytest.raises(ValueError):
        box_from_points(np.zeros((0, 2)))
    norm = frame_px_to_norm(np.array([[640.0, 360.0, 128.0]]), SIZE)
    np.testing.assert_allclose(norm, [[0.5, 0.5, 0.1]])


def _pose(left_wrist, right_wrist, shoulder_w=100.0):
    import numpy as np

    pts = np.zeros((33, 2))
    pts[11] = (700, 300)
    pts[12] = (700 - shoulder_w, 300)
    pts[13], pts[14] = (720, 400), (580, 400)  # elbows
    for wrist, base in ((15, left_wrist), (16, right_wrist)):
        pts[wrist] = base
        pts[wrist + 2] = (base[0] + 5, base[1] - 20)  # pinky
        pts[wrist + 4] = (base[0] - 5, base[1] - 20)  # index
        pts[wrist + 6] = (base[0] - 10, base[1] - 10)  # thumb
    return pts


def test_hand_boxes_from_pose_put_the_raised_hand_first_and_size_by_shoulders():
    import numpy as np

    from services.vision_worker.roi import hand_boxes_from_pose

    pts = _pose(left_wrist=(730, 480), right_wrist=(570, 250))  # right wrist above its elbow
    boxes = hand_boxes_from_pose(pts)
    assert len(boxes) == 2
    raised = boxes[0]
    assert raised.cx < 600 and raised.cy < 250  # beyond the wrist, towards the fingers
    assert raised.w == raised.h == 50.0  # half the shoulder width
    vis = np.ones(33)
    vis[15] = 0.1  # left wrist not seen
    assert len(hand_boxes_from_pose(pts, vis)) == 1
    with pytest.raises(ValueError):
        hand_boxes_from_pose(np.zeros((21, 2)))


def test_upscale_window_keeps_its_side_at_the_edge_and_crop_pads_black():
    import numpy as np

    from services.vision_worker.roi import crop_padded, upscale_window

    w = upscale_window(Box(1270, 5, 10, 10), SIZE, scale=6.0, min_side=64)
    assert (w.w, w.h) == (64, 64) and w.x + w.w > 1280 and w.y < 0
    image = np.full((720, 1280, 3), 200, dtype=np.uint8)
    crop = crop_padded(image, w)
    assert crop.shape == (64, 64, 3)
    inside = crop[-w.y :, : 1280 - w.x]
    assert (inside == 200).all()
    assert (crop[: -w.y] == 0).all() and (crop[:, 1280 - w.x :] == 0).all()
    assert upscale_window(Box(600, 300, 40, 40), SIZE, scale=6.0, min_side=64).w == 240


def test_window_anchor_stays_while_the_hand_is_well_inside_and_moves_when_it_nears_an_edge_or_resizes():
    from services.vision_worker.roi import WindowAnchor

    anchor = WindowAnchor(scale=3.0, min_side=256, margin=0.1, max_resize=1.5)
    first = anchor.place(Box(600, 300, 100, 100), SIZE)
    assert first == roi_window(Box(600, 300, 100, 100), SIZE) and anchor.generation == 1
    # A small shift and a small change of size: the same window, the same generation.
    assert anchor.place(Box(630, 280, 110, 105), SIZE) == first and anchor.generation == 1
    # The hand's edge within 10 % of the window's edge: a new window centred on it.
    near_edge = Box(first.x + first.w - 0.05 * first.w - 100, 300, 100, 100)
    moved = anchor.place(near_edge, SIZE)
    assert moved == roi_window(near_edge, SIZE) and moved != first and anchor.generation == 2
    # The hand grew by more than 1.5x against the window: a new window, though it is still inside.
    grown = Box(moved.x + moved.w / 2 - 80, moved.y + moved.h / 2 - 80, 160, 160)
    assert anchor.place(grown, SIZE).w == 480 and anchor.generation == 3
    anchor.reset()
    assert anchor.window is None
    assert anchor.place(grown, SIZE).w == 480 and anchor.generation == 4  # a reset always starts a new window
    with pytest.raises(ValueError):
        WindowAnchor(margin=0.5)
    with pytest.raises(ValueError):
        WindowAnchor(max_resize=0.9)
