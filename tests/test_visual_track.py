import typing

import numpy as np
import pytest

from services.vision_worker import roi
from services.vision_worker.visual_track import VisualTracker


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
