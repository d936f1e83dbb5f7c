"""Shape features ignore handedness, rotation and size; the direction rules keep left/right/up; the shipped ONNX
graph does both (so it is checked through GestureClassifier, the way the pipeline calls it)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from offline import shape_model as S
from services.vision_worker import features as F
from services.vision_worker.classifier import GestureClassifier
from shared.config import REPO_ROOT

POINT_LEFT_ROW = (
    "0.0000,0.0000,-0.1186,-0.2213,-0.3043,-0.2885,-0.4545,-0.2806,-0.5494,-0.2213,-0.4545,-0.3241,-0.7233,"
    "-0.3399,-0.8775,-0.3399,-1.0000,-0.3399,-0.4941,-0.1937,-0.6245,-0.1937,-0.5534,-0.1897,-0.4664,-0.1897,"
    "-0.4862,-0.0672,-0.5613,-0.0909,-0.4980,-0.0909,-0.4308,-0.0830,-0.4585,0.0514,-0.4941,0.0079,-0.4348,"
    "0.0040,-0.3715,0.0079"
)
OPEN_PALM_ROW = (
    "0.0000,0.0000,0.2008,-0.0512,0.3661,-0.1811,0.4843,-0.3071,0.5945,-0.3819,0.2638,-0.4606,0.3425,-0.6575,"
    "0.3937,-0.7835,0.4291,-0.9016,0.1496,-0.5000,0.1969,-0.7244,0.2323,-0.8740,0.2559,-1.0000,0.0354,-0.4882,"
    "0.0315,-0.7047,0.0354,-0.8504,0.0394,-0.9764,-0.0748,-0.4291,-0.1457,-0.5787,-0.1850,-0.6850,-0.2205,-0.7874"
)


def row(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split(",")], dtype=np.float32)


def rotate(kz: np.ndarray, degrees: float) -> np.ndarray:
    """Rotate a kz42 row about the wrist (y down, so +90° turns up into the image's right)."""
    t = math.radians(degrees)
    p = kz.reshape(21, 2).astype(np.float64)
    c, s = math.cos(t), math.sin(t)
    out = np.column_stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]])
    return F.normalize_kz42(out.reshape(1, 42))[0]


def mirror(kz: np.ndarray) -> np.ndarray:
    out = kz.copy()
    out[0::2] = -out[0::2]
    return out


def test_shape_features_ignore_mirror_rotation_and_size() -> None:
    base = S.shape_features(row(OPEN_PALM_ROW)[None])[0]
    assert base.shape == (S.N_SHAPE_FEATURES,)
    palm = row(OPEN_PALM_ROW)
    for variant in (mirror(palm), rotate(palm, 37.0), rotate(mirror(palm), -80), palm * 0.3):
        np.testing.assert_allclose(S.shape_features(variant[None])[0], base, atol=2e-4)
    # A different hand shape gives different features.
    assert np.abs(S.shape_features(row(POINT_LEFT_ROW)[None])[0] - base).max() > 0.1


def test_direction_rules_keep_left_right_and_up() -> None:
    left = row(POINT_LEFT_ROW)
    point_only = np.zeros((1, 6))
    point_only[0, S.SHAPES.index("point")] = 1.0
    labels = ["open_palm", "fist", "thumbs_up", "thumbs_down", "pointing_up", "victory", "point_left_user",
              "point_right_user", "other"]

    def label_of(kz: np.ndarray) -> str:
        p = S.combine_shapes(point_only, kz[None])[0]
        assert p.sum() == pytest.approx(1.0, abs=1e-5)
        return labels[int(np.argmax(p))]

    assert label_of(left) == "point_left_user"
    assert label_of(mirror(left)) == "point_right_user"
    assert label_of(rotate(left, 90)) == "pointing_up"  # image-left turned a quarter clockwise points up
    assert label_of(rotate(left, -90)) == "other"  # pointing at the floor is no command


def test_thumb_rule_separates_up_down_and_sideways() -> None:
    thumb_only = np.zeros((1, 6))
    thumb_only[0, S.SHAPES.index("thumb")] = 1.0
    kz = np.zeros((21, 2))
    kz[[5, 9, 13, 17]] = [[0.3, -0.3], [0.3, -0.1], [0.3, 0.1], [0.3, 0.3]]  # knuckles of a fist held sideways
    for angle, want in ((0, 2), (30, 2), (180, 3), (150, 3), (90, 8), (-90, 8)):
        t = math.radians(angle)
        k = kz.copy()
        k[4] = k[[5, 9, 13, 17]].mean(axis=0) + np.array([math.sin(t), -math.cos(t)])  # tip `angle` from up
        p = S.combine_shapes(thumb_only, F.normalize_kz42(k.reshape(1, 42)))[0]
        assert int(np.argmax(p)) == want, (angle, p)


@pytest.fixture(scope="module")
def clf() -> GestureClassifier:
    return GestureClassifier(REPO_ROOT / "models" / "gesture_classifier.onnx")


def test_shipped_model_is_handedness_invariant_and_reads_direction(clf: GestureClassifier) -> None:
    palm = row(OPEN_PALM_ROW)
    np.testing.assert_allclose(clf.probabilities(palm), clf.probabilities(mirror(palm)), atol=1e-4)
    np.testing.assert_allclose(clf.probabilities(palm), clf.probabilities(rotate(palm, 10.0)), atol=0.05)
    left = row(POINT_LEFT_ROW)
    assert clf.predict(left[None])[0][0] == "point_left_user"
    assert clf.predict(mirror(left)[None])[0][0] == "point_right_user"
    assert clf.predict(rotate(left, 90)[None])[0][0] == "pointing_up"


def test_shipped_model_is_small_and_fast(clf: GestureClassifier) -> None:
    import time

    assert (REPO_ROOT / "models" / "gesture_classifier.onnx").stat().st_size < 300_000
    x = row(OPEN_PALM_ROW)[None]
    clf.probabilities(x)
    t0 = time.perf_counter()
    for _ in range(200):
        clf.probabilities(x)
    per_hand_ms = (time.perf_counter() - t0) / 200 * 1000
    assert per_hand_ms < 1.0, f"{per_hand_ms:.3f} ms per hand"
