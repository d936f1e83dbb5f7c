"""Appearance classifier: reads a gesture from the low-resolution pixels of a hand box, for hands too small for
MediaPipe's landmarks (about 28 px tall at 5 m, 14 px at 10 m, 9 px at 15 m on the Tello camera).

onnxruntime and OpenCV only, no torch: the model is trained by offline/train_appearance.py and exported to ONNX,
and a running service stays small. The contract of the ONNX graph:
- input  "image" float32 [N, 3, S, S]: RGB in [0, 1], S = APPEARANCE_INPUT (the graph normalises it itself);
- output "probs" float32 [N, len(labels)]: softmax of the logits divided by a fitted temperature, so a score of 0.7
  is right about 70 % of the time on range-like crops (the model card says on which data). The graph averages the
  logits of the crop and its mirror image (a left and a right hand show the same gesture), so callers never flip.

The crop is a square window around the hand box, `context` × the box's longer side (appearance_window). The training
photos are tight hand crops without surroundings, so the trainer fills the context band with the crop's own edge
pixels; `fill="replicate"` does the same at run time (only the box's pixels are read, the band is their edge
replicated), `fill="image"` takes the real surroundings from the frame. bench/appearance_range.py measures both.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from services.vision_worker.classifier import (
    ModelError,
    OnnxModelFile,
    best_labels,
    check_probe,
    default_models_dir,
    open_session,
    read_labels,
)
from shared.vocabulary import OTHER, PHOTO_GESTURES

APPEARANCE_INPUT = 32
# Window side = CONTEXT × the box's longer side. Large enough that a box off by ±15 % (a detector's error at range)
# still holds the whole hand, small enough that little made-up context (training) or clutter (run time) is seen.
CONTEXT = 1.25
MODEL_FILE = "appearance_classifier.onnx"
LABELS_FILE = "appearance_labels.json"
INPUT_NAME = "image"
OUTPUT_NAME = "probs"
# The model's vocabulary: gesture_labels.json without the two sideways pointing classes (HaGRID has none).
APPEARANCE_LABELS: tuple[str, ...] = PHOTO_GESTURES
Fill = Literal["image", "replicate"]


def appearance_window(
    box_px: tuple[float, float, float, float], image_size: tuple[int, int], context: float = CONTEXT
) -> tuple[int, int, int, int]:
    """Square window (x, y, side, side) in whole pixels centred on the hand box (x, y, w, h), side = context ×
    max(w, h) (at least 1 px). image_size is (width, height); it is not used to clip: the window may reach outside
    the image and crop_for_appearance pads that part (black), so the hand stays centred and keeps its scale."""
    x, y, w, h = (float(v) for v in box_px)
    if not (w > 0 and h > 0) or not all(math.isfinite(v) for v in (x, y, w, h)):
        raise ValueError(f"box must be finite with a positive size, got {box_px}")
    if not context > 0:
        raise ValueError(f"context must be positive, got {context}")
    iw, ih = image_size
    if iw <= 0 or ih <= 0:
        raise ValueError(f"image size must be positive, got {image_size}")
    side = max(1, round(context * max(w, h)))
    cx, cy = x + w / 2, y + h / 2
    x0 = math.floor(cx - side / 2 + 0.5)
    y0 = math.floor(cy - side / 2 + 0.5)
    return x0, y0, side, side


def _cut(img: np.ndarray, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """img[y0:y0+h, x0:x0+w] where parts outside img are black."""
    ih, iw = img.shape[:2]
    out = np.zeros((h, w, *img.shape[2:]), dtype=img.dtype)
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(iw, x0 + w), min(ih, y0 + h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def resize_to_input(img: np.ndarray, size: int = APPEARANCE_INPUT) -> np.ndarray:
    """Square image → size × size: INTER_AREA when shrinking (averages, no aliasing), INTER_LINEAR when enlarging."""
    if img.shape[0] == size and img.shape[1] == size:
        return img
    interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


def crop_for_appearance(
    rgb: np.ndarray,
    box_px: tuple[float, float, float, float],
    context: float = CONTEXT,
    fill: Fill = "replicate",
    size: int = APPEARANCE_INPUT,
) -> np.ndarray:
    """The classifier's input for one hand: uint8 RGB (size, size, 3), HWC (AppearanceClassifier.predict converts).

    fill="image": the window's pixels from the frame (black outside it). fill="replicate": only the box's pixels,
    the rest of the window their edge replicated, which is how the training crops are made (their photos have no
    surroundings); a box that reaches outside the frame is cut to the frame first."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image (h, w, 3), got {rgb.dtype} {rgb.shape}")
    ih, iw = rgb.shape[:2]
    x0, y0, side, _ = appearance_window(box_px, (iw, ih), context)
    if fill == "image":
        win = _cut(rgb, x0, y0, side, side)
    elif fill == "replicate":
        x, y, w, h = box_px
        bx0, by0 = max(0, round(x)), max(0, round(y))
        bx1, by1 = min(iw, round(x + w)), min(ih, round(y + h))
        if bx1 <= bx0 or by1 <= by0:
            # Nothing of the box is inside the frame: there is no hand to read.
            win = np.zeros((side, side, 3), dtype=np.uint8)
        else:
            box = rgb[by0:by1, bx0:bx1]
            win = cv2.copyMakeBorder(
                box,
                max(0, by0 - y0),
                max(0, y0 + side - by1),
                max(0, bx0 - x0),
                max(0, x0 + side - bx1),
                cv2.BORDER_REPLICATE,
            )
            # The box may stick out of the window (context < 1): cut the window out of the padded box.
            win = win[max(0, y0 - by0) :, max(0, x0 - bx0) :][:side, :side]
    else:
        raise ValueError(f"fill must be 'image' or 'replicate', got {fill!r}")
    return resize_to_input(np.ascontiguousarray(win), size)


def to_input(crops: np.ndarray) -> np.ndarray:
    """uint8 crops (n, S, S, 3) or one (S, S, 3), RGB → float32 (n, 3, S, S) in [0, 1], the ONNX input."""
    x = np.asarray(crops)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[3] != 3:
        raise ValueError(f"crops must have shape (n, S, S, 3) or (S, S, 3), got {x.shape}")
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2), dtype=np.float32) / 255.0


class AppearanceClassifier(OnnxModelFile):
    """Loads `appearance_classifier.onnx` + `appearance_labels.json` and classifies hand crops (crop_for_appearance)."""

    def __init__(self, model_path: str | Path | None = None, labels_path: str | Path | None = None) -> None:
        self.model_path = Path(model_path) if model_path is not None else default_models_dir() / MODEL_FILE
        self.labels_path = Path(labels_path) if labels_path is not None else self.model_path.with_name(LABELS_FILE)
        if not self.model_path.is_file():  # named before its labels file, as the gesture model is
            raise ModelError(f"appearance model not found: {self.model_path}")
        self.labels: list[str] = read_labels(self.labels_path, "appearance labels")
        if OTHER not in self.labels:
            # Rejecting a low-confidence or unreadable hand means mapping it to `other`: it must be a label.
            raise ModelError(f"{self.labels_path} has no 'other' label: {self.labels}")
        self._session, self._sha256 = open_session(self.model_path, "appearance model")
        self._check_signature()

    def _check_signature(self) -> None:
        shape = self._only_input(INPUT_NAME).shape
        if len(shape) != 4 or shape[1] != 3 or not isinstance(shape[2], int) or shape[2] != shape[3]:
            raise ModelError(f"{self.model_path}: input must be [N, 3, S, S] with a fixed S, got {shape}")
        self.input_size = int(shape[2])
        self._require_output(OUTPUT_NAME)
        # Run it once on a batch of two: checks the batch dimension is dynamic and learns the output width for sure.
        probe = self._session.run(
            [OUTPUT_NAME], {INPUT_NAME: np.zeros((2, 3, self.input_size, self.input_size), dtype=np.float32)}
        )[0]
        check_probe(probe, self.model_path, self.labels_path, len(self.labels), OUTPUT_NAME)

    def crop(self, rgb: np.ndarray, box_px: tuple[float, float, float, float], context: float = CONTEXT,
             fill: Fill = "replicate") -> np.ndarray:
        """crop_for_appearance at this model's input size."""
        return crop_for_appearance(rgb, box_px, context=context, fill=fill, size=self.input_size)

    def probabilities(self, crops: np.ndarray) -> np.ndarray:
        """Calibrated class probabilities (n, len(labels)) for uint8 RGB crops (n, S, S, 3) or one (S, S, 3)."""
        x = to_input(crops)
        if x.shape[2:] != (self.input_size, self.input_size):
            raise ValueError(f"crops must be {self.input_size}×{self.input_size}, got {x.shape[2]}×{x.shape[3]}")
        if x.shape[0] == 0:
            return np.zeros((0, len(self.labels)), dtype=np.float32)
        return self._session.run([OUTPUT_NAME], {INPUT_NAME: x})[0]

    def predict(self, crops: np.ndarray) -> list[tuple[str, float]]:
        """Best label and its calibrated probability for each crop; a caller applies its own confidence floor
        (a score under it means "no action", like the commander does with the landmark classifier)."""
        return best_labels(self.probabilities(crops), self.labels)
