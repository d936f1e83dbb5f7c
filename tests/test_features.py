"""kz42 features: the CSV's normalisation, the mirror convention, and invariance to where/how big the hand is."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from landmark_rows import OPEN_PALM_ROW, POINT_LEFT_ROW

from services.vision_worker.features import N_FEATURES, kz42_batch, kz42_features, normalize_kz42
from shared.config import data_dir


def parse(row: str) -> np.ndarray:
    return np.array([float(v) for v in row.split(",")])


def integer_pixels(row: np.ndarray, wrist: tuple[int, int]) -> np.ndarray:
    """Rebuild the logger's integer pixel landmarks: find the divisor D (the max |offset| in pixels) for which
    every value × D is a whole number of pixels to within the CSV's 4-decimal rounding."""
    for d in range(10, 3000):
        scaled = row * d
        if np.all(np.abs(scaled - np.round(scaled)) <= d * 5e-5 + 1e-9):
            rel = np.round(scaled).reshape(21, 2)
            return rel + np.asarray(wrist, dtype=np.float64)
    raise AssertionError("no integer pixel reconstruction found")


def kz42_round(points: np.ndarray, mirrored: bool = True) -> list[str]:
    return [f"{v:.4f}" for v in kz42_features(points, mirrored=mirrored)]


def test_matches_csv_row_exactly_from_integer_pixels() -> None:
    row = parse(OPEN_PALM_ROW)
    pts = integer_pixels(row, wrist=(412, 388))
    assert kz42_round(pts) == OPEN_PALM_ROW.split(",")


def test_matches_csv_rows_from_the_shared_data() -> None:
    data = data_dir()
    path = data / "landmarks" / "landmarks_kz42.csv" if data else None
    if path is None or not path.is_file():
        pytest.skip("shared data not found (set SKYHAND_DATA): landmarks/landmarks_kz42.csv")
    cols = [f"{a}{i}" for i in range(21) for a in ("x", "y")]
    rng = np.random.default_rng(7)
    checked = 0
    with Path(path).open(newline="") as f:
        for k, rec in enumerate(csv.DictReader(f)):
            if k % 997:  # every 997th row: spread over all sources, still fast
                continue
            text = [rec[c] for c in cols]
            row = np.array([float(v) for v in text])
            wrist = (int(rng.integers(0, 1280)), int(rng.integers(0, 720)))
            got = kz42_round(integer_pixels(row, wrist), mirrored=rec["mirrored_frame"] == "1")
            # The CSV writes -0.0 as "-0.0000" in places; compare as numbers at the stored precision.
            assert np.array_equal(np.array(got, dtype=float), row), f"row {k} of {rec['source']}"
            checked += 1
    assert checked >= 20


def test_invariant_to_translation_and_scale() -> None:
    rel = parse(OPEN_PALM_ROW).reshape(21, 2)
    base = kz42_features(rel * 100 + (300, 200), mirrored=True)
    for scale, offset in ((37.0, (5.0, 700.0)), (512.0, (1000.5, 10.25)), (3.3, (0.0, 0.0))):
        np.testing.assert_allclose(kz42_features(rel * scale + offset, mirrored=True), base, atol=1e-6)


def test_shape_is_not_squashed() -> None:
    """x and y share one divisor: stretching only x must change the feature (aspect is kept)."""
    rel = parse(OPEN_PALM_ROW).reshape(21, 2)
    stretched = rel * (2.0, 1.0)
    assert not np.allclose(kz42_features(stretched * 100, mirrored=True), kz42_features(rel * 100, mirrored=True))


def test_unmirrored_input_equals_flipped_frame() -> None:
    """Features of a hand in an unmirrored frame must equal those of the same frame flipped horizontally."""
    width = 1280
    pts = parse(POINT_LEFT_ROW).reshape(21, 2) * 150 + (640, 360)
    flipped = pts.copy()
    flipped[:, 0] = (width - 1) - flipped[:, 0]
    np.testing.assert_allclose(kz42_features(pts, mirrored=False), kz42_features(flipped, mirrored=True), atol=1e-6)
    # And mirrored=False is exactly x negated.
    a = kz42_features(pts, mirrored=False).reshape(21, 2)
    b = kz42_features(pts, mirrored=True).reshape(21, 2)
    np.testing.assert_allclose(a[:, 0], -b[:, 0], atol=1e-7)
    np.testing.assert_allclose(a[:, 1], b[:, 1], atol=1e-7)


def test_pointing_to_own_left_on_the_drone_camera() -> None:
    """A user facing the (unmirrored) drone camera points to their own left: the finger goes to the image's
    right. In the training convention the user's left is negative x, so the index tip must come out negative."""
    wrist = np.array([600.0, 400.0])
    pts = np.tile(wrist, (21, 1))
    pts[5:9] = wrist + np.array([[20, -10], [60, -10], [90, -10], [120, -10]])  # index finger to image right
    for i, j in ((9, 12), (13, 16), (17, 20)):
        pts[i : j + 1] = wrist + np.array([25.0, 0.0])  # curled fingers near the palm
    feats = kz42_features(pts, mirrored=False).reshape(21, 2)
    assert feats[8, 0] == pytest.approx(-1.0)
    assert kz42_features(pts, mirrored=True).reshape(21, 2)[8, 0] == pytest.approx(1.0)


def test_accepts_z_column_and_ignores_it() -> None:
    rel = parse(OPEN_PALM_ROW).reshape(21, 2) * 80 + 300
    with_z = np.concatenate([rel, np.linspace(-5, 5, 21)[:, None]], axis=1)
    np.testing.assert_array_equal(kz42_features(with_z, mirrored=True), kz42_features(rel, mirrored=True))


def test_output_contract() -> None:
    f = kz42_features(parse(OPEN_PALM_ROW).reshape(21, 2) * 90, mirrored=True)
    assert f.shape == (N_FEATURES,) and f.dtype == np.float32
    assert f[0] == 0.0 and f[1] == 0.0
    assert np.max(np.abs(f)) == pytest.approx(1.0)
    assert kz42_batch([], mirrored=False).shape == (0, N_FEATURES)
    assert kz42_batch([f.reshape(21, 2)] * 3, mirrored=True).shape == (3, N_FEATURES)


def test_degenerate_and_bad_input() -> None:
    assert not np.any(kz42_features(np.full((21, 2), 5.0), mirrored=False))
    with pytest.raises(ValueError):
        kz42_features(np.zeros((20, 2)), mirrored=False)
    with pytest.raises(ValueError):
        kz42_features(np.zeros((21, 4)), mirrored=False)
    bad = np.zeros((21, 2))
    bad[3, 1] = np.nan
    with pytest.raises(ValueError):
        kz42_features(bad, mirrored=False)


def test_normalize_kz42_restores_max_abs() -> None:
    f = parse(OPEN_PALM_ROW)[None, :] * 0.5
    out = normalize_kz42(f)
    assert np.max(np.abs(out)) == pytest.approx(1.0)
    np.testing.assert_allclose(out[0], parse(OPEN_PALM_ROW), atol=1e-6)
