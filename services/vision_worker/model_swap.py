"""Swapping the gesture classifier of running workers: checking an offered model, and offering one.

A worker never trusts an offered model: the bytes must match their sha256, load in onnxruntime, have the
expected input and a softmax output, and agree with their labels (GestureClassifier checks all of it).
A refused model leaves the current one in place.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from pathlib import Path

from services.vision_worker.classifier import GestureClassifier, ModelError
from shared.messages import ModelUpdate


def load_offered(update: ModelUpdate, keep_dir: Path | None = None) -> GestureClassifier:
    """The classifier in ``update``, or ModelError saying why it cannot be used."""
    digest = hashlib.sha256(update.onnx).hexdigest()
    if digest != update.sha256:
        raise ModelError(f"checksum mismatch: the bytes hash to {digest[:12]}, the offer says {update.sha256[:12]}")
    root = Path(keep_dir) if keep_dir else Path(tempfile.mkdtemp(prefix="skyhand-model-"))
    folder = root / update.sha256[:12]
    existed = folder.is_dir()
    folder.mkdir(parents=True, exist_ok=True)
    model_path = folder / "gesture_classifier.onnx"
    labels_path = folder / "gesture_labels.json"
    model_path.write_bytes(update.onnx)
    labels_path.write_text(json.dumps(update.labels))
    try:
        return GestureClassifier(model_path, labels_path)
    except ModelError:
        # A refused model leaves nothing behind: a worker offered many bad files must not fill its disk.
        if not existed:
            shutil.rmtree(folder if keep_dir else root, ignore_errors=True)
        raise


def offer_from_files(model_path: Path, labels_path: Path | None, stamp_ns: int) -> ModelUpdate:
    """A model offer read from its files (labels: ``gesture_labels.json`` beside the model by default); the
    publisher that sends it stamps drone, seq and sender."""
    model_path = Path(model_path)
    labels_path = Path(labels_path) if labels_path else model_path.with_name("gesture_labels.json")
    card_path = model_path.with_name("gesture_model_card.json")
    try:
        onnx = model_path.read_bytes()
        labels = json.loads(labels_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"cannot read the model to offer: {exc}") from exc
    card = json.loads(card_path.read_text()) if card_path.is_file() else {}
    return ModelUpdate(stamp_ns=stamp_ns, onnx=onnx, labels=labels, sha256=hashlib.sha256(onnx).hexdigest(),
                       card=card)
