"""The committed gesture model: loads, matches its card, classifies real rows, and bad files are refused."""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from services.vision_worker.classifier import LABELS_FILE, MODEL_FILE, GestureClassifier, ModelError
from shared.config import REPO_ROOT, data_dir

MODELS = REPO_ROOT / "models"
EXPECTED_LABELS = [
    "open_palm",
    "fist",
    "thumbs_up",
    "thumbs_down",
    "pointing_up",
    "victory",
    "point_left_user",
    "point_right_user",
    "other",
]
# A landmarks_kz42.csv row (g01 "Open"), so the model is checked on real data even without the shared folder.
OPEN_PALM_ROW = (
    "0.0000,0.0000,0.2008,-0.0512,0.3661,-0.1811,0.4843,-0.3071,0.5945,-0.3819,0.2638,-0.4606,0.3425,-0.6575,"
    "0.3937,-0.7835,0.4291,-0.9016,0.1496,-0.5000,0.1969,-0.7244,0.2323,-0.8740,0.2559,-1.0000,0.0354,-0.4882,"
    "0.0315,-0.7047,0.0354,-0.8504,0.0394,-0.9764,-0.0748,-0.4291,-0.1457,-0.5787,-0.1850,-0.6850,-0.2205,-0.7874"
)


@pytest.fixture(scope="module")
def clf() -> GestureClassifier:
    return GestureClassifier(MODELS / MODEL_FILE)


def test_committed_model_loads_and_matches_its_card(clf: GestureClassifier) -> None:
    assert clf.labels == EXPECTED_LABELS
    digest = hashlib.sha256((MODELS / MODEL_FILE).read_bytes()).hexdigest()
    assert clf.model_hash == digest[:12] and len(clf.model_hash) == 12
    card = json.loads((MODELS / "gesture_model_card.json").read_text())
    assert card["sha256"] == digest, "model card describes another model: retrain or fix the card"
    assert card["labels"] == EXPECTED_LABELS
    # Person-disjoint (group-fold) validation on the landmark CSV, every label scored.
    assert set(card["validation"]["landmarks_csv"]["per_class"]) == set(EXPECTED_LABELS)
    assert card["validation"]["landmarks_csv"]["overall"]["accuracy"] > 0.85


def test_probabilities_contract(clf: GestureClassifier) -> None:
    x = np.random.default_rng(0).uniform(-1, 1, (5, 42)).astype(np.float32)
    p = clf.probabilities(x)
    assert p.shape == (5, 9)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-5)
    assert clf.probabilities(np.zeros((0, 42))).shape == (0, 9)
    assert clf.probabilities(x[0]).shape == (1, 9)
    preds = clf.predict(x)
    assert len(preds) == 5 and all(lbl in EXPECTED_LABELS and 0 < s <= 1 for lbl, s in preds)
    with pytest.raises(ValueError):
        clf.probabilities(np.zeros((2, 40)))


def test_embedded_open_palm_row(clf: GestureClassifier) -> None:
    row = np.array([float(v) for v in OPEN_PALM_ROW.split(",")], dtype=np.float32)
    ((label, score),) = clf.predict(row[None, :])
    assert label == "open_palm" and score > 0.5


def test_predicts_real_rows_of_every_class(clf: GestureClassifier) -> None:
    data = data_dir()
    path = data / "landmarks" / "landmarks_kz42.csv" if data else None
    if path is None or not path.is_file():
        pytest.skip("shared data not found (set SKYHAND_DATA): landmarks/landmarks_kz42.csv")
    cols = [f"{a}{i}" for i in range(21) for a in ("x", "y")]
    rows: dict[str, list[list[float]]] = {c: [] for c in EXPECTED_LABELS}
    with Path(path).open(newline="") as f:
        for rec in csv.DictReader(f):
            if rec["target"] in rows:
                rows[rec["target"]].append([float(rec[c]) for c in cols])
    for label, all_rows in rows.items():
        # Ten rows spread over the class (so over its recorders), not its first ten: g06's first "Right" rows are
        # an open hand held sideways, i.e. label noise, which a model should not be required to learn.
        xs = [all_rows[i] for i in np.linspace(0, len(all_rows) - 1, 10).astype(int)]
        preds = [p for p, _ in clf.predict(np.array(xs, dtype=np.float32))]
        assert sum(p == label for p in preds) >= 8, f"{label}: {preds}"


def _copy_model(tmp_path: Path) -> Path:
    shutil.copy(MODELS / MODEL_FILE, tmp_path / MODEL_FILE)
    shutil.copy(MODELS / LABELS_FILE, tmp_path / LABELS_FILE)
    return tmp_path / MODEL_FILE


def test_refuses_a_corrupt_model_file(tmp_path: Path) -> None:
    model = _copy_model(tmp_path)
    model.write_bytes(b"this is not an onnx model" * 10)
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        GestureClassifier(model)


def test_refuses_a_truncated_model_file(tmp_path: Path) -> None:
    model = _copy_model(tmp_path)
    model.write_bytes(model.read_bytes()[:1000])
    with pytest.raises(ModelError):
        GestureClassifier(model)


def test_refuses_labels_that_do_not_match(tmp_path: Path) -> None:
    model = _copy_model(tmp_path)
    (tmp_path / LABELS_FILE).write_text(json.dumps(EXPECTED_LABELS[:-1]))
    with pytest.raises(ModelError, match="8 labels"):
        GestureClassifier(model)
    (tmp_path / LABELS_FILE).write_text(json.dumps([*EXPECTED_LABELS[:-1], "fist"]))
    with pytest.raises(ModelError, match="repeats"):
        GestureClassifier(model)
    (tmp_path / LABELS_FILE).write_text("{not json")
    with pytest.raises(ModelError):
        GestureClassifier(model)
    (tmp_path / LABELS_FILE).unlink()
    with pytest.raises(ModelError, match="cannot read labels"):
        GestureClassifier(model)


@pytest.mark.parametrize(
    ("width", "input_name", "output_name", "last_op", "error"),
    [
        (40, "features", "probs", "Softmax", r"input must be \[N, 42\]"),
        (42, "landmarks", "probs", "Softmax", "expected one input named 'features'"),
        (42, "features", "scores", "Softmax", "no output named 'probs'"),
        (42, "features", "probs", "Relu", "not a softmax"),
    ],
)
def test_refuses_a_model_with_the_wrong_signature(tmp_path: Path, width: int, input_name: str, output_name: str,
                                                  last_op: str, error: str) -> None:
    onnx = pytest.importorskip("onnx", reason="building a test model needs onnx (pip install -e '.[train]')")
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.zeros((9, width), dtype=np.float32), "w")
    b = numpy_helper.from_array(np.zeros(9, dtype=np.float32), "b")
    last = helper.make_node(last_op, ["logits"], [output_name], **({"axis": 1} if last_op == "Softmax" else {}))
    graph = helper.make_graph(
        [helper.make_node("Gemm", [input_name, "w", "b"], ["logits"], transB=1), last],
        "wrong_signature",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["N", width])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["N", 9])],
        initializer=[w, b],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    path = tmp_path / MODEL_FILE
    path.write_bytes(model.SerializeToString())
    (tmp_path / LABELS_FILE).write_text(json.dumps(EXPECTED_LABELS))
    assert onnx is not None
    with pytest.raises(ModelError, match=error):
        GestureClassifier(path)


def test_a_missing_classifier_is_reported_by_its_own_name(tmp_path: Path) -> None:
    # `--set classifier=…` with a mistyped path: neither the model nor its labels beside it exist, and the model is
    # what was asked for.
    missing = tmp_path / "mine.onnx"
    with pytest.raises(ModelError, match=f"gesture model not found: {missing}"):
        GestureClassifier(missing)
    (tmp_path / LABELS_FILE).write_text(json.dumps(["fist", "other"]))
    with pytest.raises(ModelError, match="gesture model not found"):
        GestureClassifier(missing)


def test_the_vision_worker_names_a_missing_classifier_setting(tmp_path: Path) -> None:
    from services.vision_worker.main import WorkerSettings, build_pipeline

    missing = tmp_path / "typo.onnx"
    with pytest.raises(ModelError, match=f"gesture model not found: {missing}"):
        build_pipeline(WorkerSettings(classifier=missing))
