import typing

import cv2
import numpy as np
import pytest

from services.vision_worker import roi
from services.vision_worker.visual_track import VisualTracker
from shared.config import REPO_ROOT


def frame_with_patch(x: int, y: int, patch: np.ndarray) -> np.ndarray:
    frame = np.full((360, 640, 3), 90, dtype=np.uint8)
    frame[y : y + patch.shape[0], x : x + patch.shape[1]] = patch
    return frame


def test_follows_a_moving_patch_and_keeps_the_hand_size():
    rng = np.random.default_rng(0)
    patch = rng.integers(0, 255, size=(40, 40, 3), dtype=np.uint8)
    tracker = VisualTracker(max_frames=50)
    # the "hand" is the central 20 px of the patch; the tracker follows it with its surroundings
    tracker.start(frame_with_patch(300, 150, patch), roi.Box(310, 160, 20, 20))
    box = None
    for step in range(1, 11):
        box = tracker.update(frame_with_patch(300 + 3 * step, 150 + step, patch))
        assert box is not None, step
    assert box is not None
    assert box.cx == pytest.approx(320 + 30, abs=4) and box.cy == pytest.approx(170 + 10, abs=4)
    assert box.w == pytest.approx(20, rel=0.3)


def test_gives_up_after_max_frames_and_can_be_stopped():
    rng = np.random.default_rng(1)
    patch = rng.integers(0, 255, size=(40, 40, 3), dtype=np.uint8)
    frame = frame_with_patch(100, 100, patch)
    tracker = VisualTracker(max_frames=3)
    assert tracker.update(frame) is None  # not started
    tracker.start(frame, roi.Box(110, 110, 20, 20))
    assert all(tracker.update(frame) is not None for _ in range(3))
    assert tracker.update(frame) is None and not tracker.active
    tracker.start(frame, roi.Box(110, 110, 20, 20))
    tracker.stop()
    assert tracker.update(frame) is None
    with pytest.raises(ValueError):
        VisualTracker(max_frames=0)


def test_worker_setting_lists_every_named_pipeline():
    from services.vision_worker.main import WorkerSettings
    from services.vision_worker.pipeline_config import PIPELINES

    assert set(typing.get_args(WorkerSettings.model_fields["pipeline"].annotation)) == set(PIPELINES)


def test_follows_a_receding_hand_as_it_shrinks():
    # A drone flying away: the hand and its surroundings shrink a little every frame. The box must shrink with
    # them, or the appearance classifier is handed a window mostly of background.
    rng = np.random.default_rng(2)
    scene = cv2.GaussianBlur(rng.integers(0, 255, size=(240, 240, 3), dtype=np.uint8), (5, 5), 0)
    tracker = VisualTracker(max_frames=200)

    def frame_at(scale: float) -> np.ndarray:
        side = round(240 * scale)
        frame = np.full((360, 640, 3), 90, dtype=np.uint8)
        small = cv2.resize(scene, (side, side), interpolation=cv2.INTER_AREA)
        x0, y0 = 320 - side // 2, 180 - side // 2
        frame[y0 : y0 + side, x0 : x0 + side] = small
        return frame

    tracker.start(frame_at(1.0), roi.Box(320 - 15, 180 - 15, 30, 30))
    box = None
    for step in range(1, 41):
        box = tracker.update(frame_at(0.985**step))
        assert box is not None, step
    assert box is not None
    expected = 30 * 0.985**40  # about 16.4 px
    assert box.w == pytest.approx(expected, rel=0.25)
    assert box.cx == pytest.approx(320, abs=3) and box.cy == pytest.approx(180, abs=3)


MODELS = [REPO_ROOT / "models" / name for name in ("hand_landmarker.task", "pose_landmarker_full.task")]


@pytest.mark.skipif(not all(m.is_file() for m in MODELS), reason="models missing: run `make models`")
def test_pipeline_alternates_visual_tracker_and_detector_while_following():
    from services.vision_worker.pipeline import HandPipeline

    rng = np.random.default_rng(3)
    frame = frame_with_patch(300, 150, rng.integers(0, 255, size=(40, 40, 3), dtype=np.uint8))
    with HandPipeline.named("long-range-appearance") as pipe:
        calls: list[str] = []
        pipe.detector.detect = lambda rgb, window, mirrored: calls.append("detector") or []  # too small to detect
        lost = pipe._lost
        assert lost is not None
        update = lost.tracker.update
        lost.tracker.update = lambda rgb: calls.append("tracker") or update(rgb)
        hand = roi.Box(310, 160, 20, 20)
        pipe.track_hint([hand.as_tuple()])
        lost.last_good = (cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), hand)
        for _ in range(9):
            pipe.process_bgr(frame)
            assert pipe.tracked_boxes, calls  # the tracker keeps the hand all along
    # The first frame: the detector misses and the tracker is started on the last frame the hand was found in;
    # from then on they take turns, one pass per frame.
    assert calls == ["detector", "tracker"] * 4 + ["detector"], calls
