"""Appearance classifier: window maths, crops, refusal of bad model files, and the committed model's contract."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from services.vision_worker.appearance import (
    APPEARANCE_INPUT,
    APPEARANCE_LABELS,
    LABELS_FILE,
    MODEL_FILE,
    AppearanceClassifier,
    appearance_window,
    crop_for_appearance,
    resize_to_input,
    to_input,
)
from services.vision_worker.classifier import ModelError
from shared.config import REPO_ROOT

MODELS = REPO_ROOT / "models"


# -- window maths ------------------------------------------------------------------------------------------------


def test_window_is_square_centred_and_scaled_by_context() -> None:
    box = (100.0, 50.0, 20.0, 40.0)  # centre (110, 70), longer side 40
    x, y, w, h = appearance_window(box, (640, 480), context=1.5)
    assert w == h == 60
    assert (x + w / 2, y + h / 2) == (110, 70)
    x2, y2, w2, h2 = appearance_window(box, (640, 480), context=1.0)
    assert w2 == h2 == 40 and (x2, y2) == (90, 50)
    # A wide box: the longer side is the width.
    assert appearance_window((0, 0, 50, 10), (640, 480), context=2.0)[2] == 100


def test_window_may_leave_the_image() -> None:
    x, y, w, h = appearance_window((0.0, 0.0, 10.0, 10.0), (100, 100), context=2.0)
    assert (x, y, w, h) == (-5, -5, 20, 20)
    x, y, w, _ = appearance_window((95.0, 95.0, 10.0, 10.0), (100, 100), context=2.0)
    assert x + w > 100 and y + w > 100


@pytest.mark.parametrize("box", [(0, 0, 0, 10), (0, 0, 10, -1), (float("nan"), 0, 10, 10)])
def test_window_refuses_bad_boxes(box: tuple[float, float, float, float]) -> None:
    with pytest.raises(ValueError):
        appearance_window(box, (100, 100))


def test_window_refuses_bad_context() -> None:
    with pytest.raises(ValueError):
        appearance_window((0, 0, 10, 10), (100, 100), context=0.0)


# -- crops -------------------------------------------------------------------------------------------------------


def _scene() -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """A blue 200×120 image with a red 20×40 'hand' box at (90, 40)."""
    img = np.zeros((120, 200, 3), dtype=np.uint8)
    img[:] = (0, 0, 255)
    img[40:80, 90:110] = (255, 0, 0)
    return img, (90.0, 40.0, 20.0, 40.0)


@pytest.mark.parametrize("fill", ["image", "replicate"])
def test_crop_shape_and_dtype(fill: str) -> None:
    img, box = _scene()
    crop = crop_for_appearance(img, box, context=1.5, fill=fill)  # type: ignore[arg-type]
    assert crop.shape == (APPEARANCE_INPUT, APPEARANCE_INPUT, 3)
    assert crop.dtype == np.uint8
    # Enlarging (a 60 px window → 32 px is shrinking; a tiny box is enlarging): same shape either way.
    small = crop_for_appearance(img, (95.0, 55.0, 4.0, 6.0), context=1.5, fill=fill)  # type: ignore[arg-type]
    assert small.shape == (APPEARANCE_INPUT, APPEARANCE_INPUT, 3)


def test_image_fill_shows_surroundings_replicate_fill_only_the_box() -> None:
    img, box = _scene()
    real = crop_for_appearance(img, box, context=2.0, fill="image", size=80)
    rep = crop_for_appearance(img, box, context=2.0, fill="replicate", size=80)
    blue = (real[..., 2] > 200) & (real[..., 0] < 50)
    assert blue.mean() > 0.5  # the 20×40 box fills a quarter of the 80×80 window
    assert (rep[..., 2] > 50).sum() == 0  # only red pixels: the box's edge replicated
    # The hand is centred in both.
    assert tuple(real[40, 40]) == (255, 0, 0) and tuple(rep[40, 40]) == (255, 0, 0)


def test_out_of_image_window_is_padded_black() -> None:
    img = np.full((100, 100, 3), 255, dtype=np.uint8)
    crop = crop_for_appearance(img, (0.0, 0.0, 10.0, 10.0), context=2.0, fill="image", size=20)
    assert crop.shape == (20, 20, 3)
    assert crop[:5, :, :].max() == 0 and crop[:, :5, :].max() == 0  # outside the image
    assert crop[5:, 5:, :].min() == 255  # inside
    # replicate: the box's own edge fills the band, whatever lies outside the image.
    rep = crop_for_appearance(img, (0.0, 0.0, 10.0, 10.0), context=2.0, fill="replicate", size=20)
    assert rep.min() == 255


def test_box_entirely_outside_the_image_gives_a_black_crop() -> None:
    img = np.full((50, 50, 3), 200, dtype=np.uint8)
    crop = crop_for_appearance(img, (100.0, 100.0, 10.0, 10.0), fill="replicate")
    assert crop.max() == 0


def test_crop_refuses_non_rgb_uint8() -> None:
    with pytest.raises(ValueError):
        crop_for_appearance(np.zeros((10, 10), dtype=np.uint8), (0, 0, 5, 5))
    with pytest.raises(ValueError):
        crop_for_appearance(np.zeros((10, 10, 3), dtype=np.float32), (0, 0, 5, 5))
    with pytest.raises(ValueError):
        crop_for_appearance(np.zeros((10, 10, 3), dtype=np.uint8), (0, 0, 5, 5), fill="zeros")  # type: ignore[arg-type]


def test_shrinking_averages() -> None:
    # Alternating 0/255 columns shrunk 3×: INTER_AREA averages three columns (85 or 170); sampling would give 0/255.
    stripes = np.zeros((96, 96, 3), dtype=np.uint8)
    stripes[:, ::2] = 255
    out = resize_to_input(stripes, 32)
    assert out.shape == (32, 32, 3)
    assert int(out.min()) >= 80 and int(out.max()) <= 175


def test_to_input_layout() -> None:
    crops = np.zeros((2, 32, 32, 3), dtype=np.uint8)
    crops[:, :, :, 0] = 255
    x = to_input(crops)
    assert x.shape == (2, 3, 32, 32) and x.dtype == np.float32
    assert x[:, 0].min() == 1.0 and x[:, 1:].max() == 0.0
    assert to_input(crops[0]).shape == (1, 3, 32, 32)
    with pytest.raises(ValueError):
        to_input(np.zeros((2, 32, 32), dtype=np.uint8))


# -- bad model files ---------------------------------------------------------------------------------------------


def test_missing_model_is_refused(tmp_path: Path) -> None:
    (tmp_path / LABELS_FILE).write_text(json.dumps(list(APPEARANCE_LABELS)))
    with pytest.raises(ModelError, match="appearance model not found"):
        AppearanceClassifier(tmp_path / MODEL_FILE)


@pytest.mark.parametrize(
    ("input_name", "shape", "error"),
    [
        ("image", ["N", 3, 64, 48], "fixed S"),
        ("image", ["N", 3, "S", "S"], "fixed S"),
        ("pixels", ["N", 3, 64, 64], "expected one input named 'image'"),
    ],
)
def test_a_model_with_the_wrong_input_is_refused(tmp_path: Path, input_name: str, shape: list, error: str) -> None:
    pytest.importorskip("onnx", reason="building a test model needs onnx (pip install -e '.[train]')")
    from onnx import TensorProto, helper

    n = len(APPEARANCE_LABELS)
    graph = helper.make_graph(
        [helper.make_node("ReduceMean", [input_name], ["pooled"], axes=[2, 3], keepdims=0),
         helper.make_node("Softmax", ["pooled"], ["probs"], axis=1)],
        "wrong_input",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["N", n])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)
    (tmp_path / MODEL_FILE).write_bytes(model.SerializeToString())
    (tmp_path / LABELS_FILE).write_text(json.dumps(list(APPEARANCE_LABELS)))
    with pytest.raises(ModelError, match=error):
        AppearanceClassifier(tmp_path / MODEL_FILE)


def test_corrupt_model_is_refused(tmp_path: Path) -> None:
    (tmp_path / MODEL_FILE).write_bytes(b"this is not an onnx file")
    (tmp_path / LABELS_FILE).write_text(json.dumps(list(APPEARANCE_LABELS)))
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        AppearanceClassifier(tmp_path / MODEL_FILE)


def test_missing_or_bad_labels_are_refused(tmp_path: Path) -> None:
    shutil.copy(MODELS / MODEL_FILE, tmp_path / MODEL_FILE)
    with pytest.raises(ModelError, match="cannot read appearance labels"):
        AppearanceClassifier(tmp_path / MODEL_FILE)
    (tmp_path / LABELS_FILE).write_text("{not json")
    with pytest.raises(ModelError, match="cannot read appearance labels"):
        AppearanceClassifier(tmp_path / MODEL_FILE)
    (tmp_path / LABELS_FILE).write_text(json.dumps(["fist", "fist", "other"]))
    with pytest.raises(ModelError, match="repeats"):
        AppearanceClassifier(tmp_path / MODEL_FILE)
    (tmp_path / LABELS_FILE).write_text(json.dumps(["fist", "other"]))
    with pytest.raises(ModelError, match="labels"):
        AppearanceClassifier(tmp_path / MODEL_FILE)  # the model has more outputs than two labels


# -- the committed model -----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def clf() -> AppearanceClassifier:
    return AppearanceClassifier()


def test_committed_model_matches_labels_and_card(clf: AppearanceClassifier) -> None:
    assert clf.labels == list(APPEARANCE_LABELS)
    digest = hashlib.sha256((MODELS / MODEL_FILE).read_bytes()).hexdigest()
    assert clf.model_hash == digest[:12]
    card = json.loads((MODELS / "appearance_model_card.json").read_text())
    assert card["sha256"] == digest, "model card describes another model: retrain or fix the card"
    assert card["labels"] == list(APPEARANCE_LABELS)
    assert card["input"]["shape"][2] == clf.input_size
    assert (MODELS / MODEL_FILE).stat().st_size < 1_000_000


def test_committed_model_predicts_a_label_with_probabilities(clf: AppearanceClassifier) -> None:
    img, box = _scene()
    crop = clf.crop(img, box)
    assert crop.shape == (clf.input_size, clf.input_size, 3)
    rng = np.random.default_rng(0)
    batch = np.stack([crop, rng.integers(0, 256, crop.shape, dtype=np.uint8), np.zeros_like(crop)])
    probs = clf.probabilities(batch)
    assert probs.shape == (3, len(clf.labels))
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-4)
    assert (probs >= 0).all()
    preds = clf.predict(batch)
    assert len(preds) == 3
    for (label, score), row in zip(preds, probs, strict=True):
        assert label in clf.labels
        assert score == pytest.approx(float(row.max()), abs=1e-6)
    assert clf.probabilities(np.zeros((0, clf.input_size, clf.input_size, 3), dtype=np.uint8)).shape == (0, 7)
    with pytest.raises(ValueError):
        clf.probabilities(np.zeros((1, clf.input_size + 1, clf.input_size + 1, 3), dtype=np.uint8))


@pytest.mark.parametrize("hand_px", ["48,5", "0,20", "5", "five,ten"])
def test_training_refuses_a_bad_hand_size_range(hand_px: str, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    from offline.train_appearance import main

    assert main(["--hand-px", hand_px, "--quiet"]) == 2
    assert "--hand-px" in capsys.readouterr().err


def test_training_command_line_builds_the_options_with_their_own_defaults() -> None:
    from offline import train_appearance as ta

    parse = ta.build_parser().parse_args
    assert ta.appearance_options(parse([])) == ta.AppearanceOptions()
    assert ta.AppearanceOptions().config() == ta.AppearanceConfig()
    got = ta.appearance_options(parse(["--channels", "8,16,32,48", "--hand-px", "10,40", "--epochs", "2"]))
    assert got == ta.AppearanceOptions(channels=(8, 16, 32, 48), hand_px_min=10.0, hand_px_max=40.0, epochs=2)
    assert got.config() == ta.AppearanceConfig(channels=(8, 16, 32, 48), hand_px_min=10.0, hand_px_max=40.0, epochs=2)
    with pytest.raises(ta.OptionError, match="--channels needs 4 stages"):
        ta.appearance_options(parse(["--channels", "8,16"]))
    with pytest.raises(ValueError):
        ta.AppearanceOptions(shift=1.5)
