import numpy as np
import pytest

from services.vision_worker.fusion import decide, fuse, landmark_weight, to_labels

LABELS = ["open_palm", "fist", "victory", "other"]


def test_landmark_weight_moves_from_appearance_to_landmarks_with_size():
    assert landmark_weight(0, 48, 0.5) == pytest.approx(0.5)
    assert landmark_weight(24, 48, 0.5) == pytest.approx(0.75)
    assert landmark_weight(60, 48, 0.5) == 1.0
    assert landmark_weight(12, 48, 0.0) == pytest.approx(0.25)
    with pytest.raises(ValueError):
        landmark_weight(30, 48, 16)


def test_fuse_pools_and_falls_back_to_the_one_present():
    lm = np.array([0.7, 0.1, 0.1, 0.1])
    app = np.array([0.1, 0.7, 0.1, 0.1])
    assert np.allclose(fuse(lm, None, 0.5), lm)
    assert np.allclose(fuse(None, app, 0.5), app)
    assert np.allclose(fuse(lm, app, 1.0), lm) and np.allclose(fuse(lm, app, 0.0), app)
    half = fuse(lm, app, 0.5)
    assert half.sum() == pytest.approx(1.0)
    assert half[0] == pytest.approx(half[1]) and half[0] > half[2]
    # agreement sharpens
    agree = fuse(lm, lm, 0.5)
    assert agree[0] == pytest.approx(0.7, abs=1e-3)
    with pytest.raises(ValueError):
        fuse(None, None, 0.5)


def test_to_labels_reorders_and_zeroes_missing_classes():
    out = to_labels(np.array([0.5, 0.5]), ["other", "fist"], LABELS)
    assert out.tolist() == [0.0, 0.5, 0.0, 0.5]


def test_decide_rejects_weak_verdicts_as_other():
    assert decide(np.array([0.9, 0.05, 0.03, 0.02]), LABELS, 0.8) == ("open_palm", pytest.approx(0.9))
    assert decide(np.array([0.5, 0.3, 0.1, 0.1]), LABELS, 0.8) == ("other", pytest.approx(0.5))
