"""Gesture classifier: the trained MLP (ONNX) run by onnxruntime on kz42 or kz42+z features.

onnxruntime, not torch, so a running service stays small; torch is only ever imported by offline/.

Two input widths are accepted (features.py): [N, 42] kz42 (older models) and [N, 64] kz42+z (kz42, the depth of the
21 landmarks and a has-depth flag). Callers may pass either width to either model: kz42 rows given to a kz42+z model
get "no depth" (flag 0), kz42+z rows given to a kz42 model lose their depth.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort

from services.vision_worker.features import N_FEATURES, N_INPUT, pad_to_input

INPUT_WIDTHS = (N_FEATURES, N_INPUT)

MODEL_FILE = "gesture_classifier.onnx"
LABELS_FILE = "gesture_labels.json"
INPUT_NAME = "features"
OUTPUT_NAME = "probs"


class ModelError(ValueError):
    """The model or its labels file is missing, unreadable or does not fit the kz42 contract."""


def default_models_dir() -> Path:
    # Imported lazily so this module stays usable where shared/ settings are not wanted (e.g. a test's tmp dir).
    from shared.config import models_dir

    return Path(models_dir())


def read_labels(path: Path, what: str = "labels") -> list[str]:
    """A labels file: a non-empty JSON list of distinct, non-empty strings (the model's output order)."""
    try:
        labels = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelError(f"cannot read {what} {path}: {exc}") from exc
    if not isinstance(labels, list) or not labels or not all(isinstance(s, str) and s for s in labels):
        raise ModelError(f"{path} must hold a non-empty JSON list of label strings")
    if len(set(labels)) != len(labels):
        raise ModelError(f"{path} repeats a label: {labels}")
    return labels


def open_session(path: Path, what: str = "model") -> tuple[ort.InferenceSession, str]:
    """An onnxruntime session on one thread for a small model file, and the file's sha256.

    One thread: the vision worker already runs MediaPipe on the other core, and a model this small gains nothing
    from a thread pool but wake-up latency."""
    try:
        model_bytes = path.read_bytes()
    except OSError as exc:
        raise ModelError(f"cannot read {what} {path}: {exc}") from exc
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        session = ort.InferenceSession(model_bytes, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for bad files
        raise ModelError(f"{path} is not a loadable ONNX model: {exc}") from exc
    return session, hashlib.sha256(model_bytes).hexdigest()


def check_probe(probe: np.ndarray, model_path: Path, labels_path: Path, n_labels: int, output: str) -> None:
    """A model's output on a probe batch of two: one probability per label, rows summing to 1."""
    if probe.shape != (2, n_labels):
        raise ModelError(f"{model_path} outputs {probe.shape[1:]} classes but {labels_path} lists {n_labels} labels")
    if not np.allclose(probe.sum(axis=1), 1.0, atol=1e-3):
        raise ModelError(f"{model_path}: output {output!r} is not a softmax (rows do not sum to 1)")


def best_labels(probs: np.ndarray, labels: list[str]) -> list[tuple[str, float]]:
    """Best label and its probability for each row of class probabilities (n, len(labels))."""
    best = np.argmax(probs, axis=1)
    return [(labels[int(i)], float(probs[r, i])) for r, i in enumerate(best)]


class OnnxModelFile:
    """What the project's ONNX classifiers share: the files they were loaded from, their session and their hash."""

    model_path: Path
    labels_path: Path
    labels: list[str]
    _session: ort.InferenceSession
    _sha256: str

    @property
    def model_hash(self) -> str:
        """First 12 hex digits of the ONNX file's sha256: names the model in messages and logs."""
        return self._sha256[:12]

    @property
    def sha256(self) -> str:
        return self._sha256

    def _only_input(self, name: str) -> ort.NodeArg:
        inputs = self._session.get_inputs()
        if len(inputs) != 1 or inputs[0].name != name:
            raise ModelError(f"{self.model_path}: expected one input named {name!r}, got {[i.name for i in inputs]}")
        return inputs[0]

    def _require_output(self, name: str) -> None:
        names = [o.name for o in self._session.get_outputs()]
        if name not in names:
            raise ModelError(f"{self.model_path}: no output named {name!r} (outputs: {names})")


class GestureClassifier(OnnxModelFile):
    """Loads `gesture_classifier.onnx` + `gesture_labels.json` and classifies (n, 42) kz42 features."""

    def __init__(
        self,
        model_path: str | Path | None = None,
        labels_path: str | Path | None = None,
    ) -> None:
        base = default_models_dir()
        self.model_path = Path(model_path) if model_path is not None else base / MODEL_FILE
        self.labels_path = Path(labels_path) if labels_path is not None else self.model_path.with_name(LABELS_FILE)
        # The model first: a mistyped model path would otherwise be reported as its (equally absent) labels file.
        if not self.model_path.is_file():
            raise ModelError(f"gesture model not found: {self.model_path}")
        self.labels: list[str] = read_labels(self.labels_path)
        self._session, self._sha256 = open_session(self.model_path, "gesture model")
        self._check_signature()

    def _check_signature(self) -> None:
        shape = self._only_input(INPUT_NAME).shape
        if len(shape) != 2 or shape[1] not in INPUT_WIDTHS:
            raise ModelError(f"{self.model_path}: input must be [N, {N_FEATURES}] or [N, {N_INPUT}], got {shape}")
        self.input_width = int(shape[1])
        self._require_output(OUTPUT_NAME)
        # The output width may be symbolic in the graph, so run it once to learn it for sure.
        probe = self._session.run([OUTPUT_NAME], {INPUT_NAME: np.zeros((2, self.input_width), dtype=np.float32)})[0]
        check_probe(probe, self.model_path, self.labels_path, len(self.labels), OUTPUT_NAME)

    @property
    def uses_depth(self) -> bool:
        """Whether the model takes the kz42+z input (and so can use MediaPipe's depth)."""
        return self.input_width == N_INPUT

    def probabilities(self, features: np.ndarray) -> np.ndarray:
        """Class probabilities (n, len(labels)) for features (n, 42) or (n, 64); a single row is accepted too."""
        x = np.asarray(features, dtype=np.float32)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] not in INPUT_WIDTHS:
            raise ValueError(f"features must have shape (n, {N_FEATURES}) or (n, {N_INPUT}), got {x.shape}")
        if x.shape[0] == 0:
            return np.zeros((0, len(self.labels)), dtype=np.float32)
        x = pad_to_input(x) if self.uses_depth else x[:, :N_FEATURES]
        return self._session.run([OUTPUT_NAME], {INPUT_NAME: np.ascontiguousarray(x)})[0]

    def predict(self, features: np.ndarray) -> list[tuple[str, float]]:
        """Best label and its probability for each row of features (n, 42) or (n, 64)."""
        return best_labels(self.probabilities(features), self.labels)
