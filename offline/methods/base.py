"""The one interface every compared hand classifier has, and the hand sample it works on.

A method classifies one hand that the shared MediaPipe detector already found: `classify(frame_rgb, hand)` gives
(label, score). `hand` carries the 21 landmarks in frame pixels and the landmark box, so a landmark method and an
image method see exactly the same detection; only the classifier differs.

Internally a method splits that call in two, so the bench can batch many hands:
`features(sample)` turns one `HandSample` (landmarks + the square hand crop cut from the frame) into the model's
input for one hand, `predict(inputs)` classifies a stack of those.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from offline.methods.render import CROP_PAD, CROP_SIZE, hand_crop
from services.vision_worker.features import N_LANDMARKS
from shared.vocabulary import PHOTO_GESTURES

if TYPE_CHECKING:  # annotations only: importing the pipeline loads MediaPipe
    from services.vision_worker.pipeline import HandResult


@dataclass(frozen=True)
class Hand:
    """One detected hand: landmarks (21, 2) or (21, 3) in pixels of the frame (z, where known, scaled like x as
    MediaPipe gives it) and their box (x, y, w, h) in pixels."""

    points_px: np.ndarray
    box_px: tuple[float, float, float, float]

    @classmethod
    def from_points(cls, points_px: np.ndarray | Sequence[Sequence[float]]) -> Hand:
        pts = np.asarray(points_px, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] != N_LANDMARKS or pts.shape[1] < 2:
            raise ValueError(f"expected 21 landmarks of shape (21, 2+), got {pts.shape}")
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        return cls(pts[:, :3], (float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])))

    @classmethod
    def from_result(cls, result: HandResult, image_size: tuple[int, int]) -> Hand:
        """From the pipeline's HandResult (landmarks normalised x/W, y/H, z/W) of a frame of `image_size` (w, h)."""
        norm = np.asarray(result.landmarks, dtype=np.float64)
        pts = norm * np.array([image_size[0], image_size[1], image_size[0]][: norm.shape[1]], dtype=np.float64)
        return cls(pts, tuple(float(v) for v in result.box_px))  # type: ignore[arg-type]


@dataclass(frozen=True)
class HandSample:
    """What any method may look at for one hand: its landmarks (frame pixels) and the square crop around them."""

    points_px: np.ndarray  # (21, 2) or (21, 3) float, frame pixels
    crop: np.ndarray  # (CROP_SIZE, CROP_SIZE, 3) uint8 RGB


def make_sample(frame_rgb: np.ndarray, hand: Hand, crop_size: int = CROP_SIZE, pad: float = CROP_PAD) -> HandSample:
    return HandSample(np.asarray(hand.points_px, dtype=np.float64), hand_crop(frame_rgb, hand.box_px, crop_size, pad))


class HandMethod(ABC):
    """A hand classifier under comparison. Subclasses set `key`, `title`, `labels` and implement the two steps."""

    key: str = ""
    title: str = ""
    # The labels the photos can teach (HaGRID has no sideways pointing).
    labels: tuple[str, ...] = PHOTO_GESTURES

    @abstractmethod
    def features(self, sample: HandSample) -> np.ndarray:
        """The model's input for one hand (landmark vector or image)."""

    @abstractmethod
    def probabilities(self, inputs: np.ndarray) -> np.ndarray:
        """(n, len(labels)) class probabilities for stacked `features` outputs."""

    def predict(self, inputs: np.ndarray) -> list[tuple[str, float]]:
        probs = self.probabilities(inputs)
        best = np.argmax(probs, axis=1)
        return [(self.labels[int(i)], float(probs[r, i])) for r, i in enumerate(best)]

    def predict_samples(self, samples: Sequence[HandSample], batch: int = 64) -> list[tuple[str, float]]:
        out: list[tuple[str, float]] = []
        for i in range(0, len(samples), batch):
            out += self.predict(np.stack([self.features(s) for s in samples[i : i + batch]]))
        return out

    def classify(self, frame_rgb: np.ndarray, hand: Hand) -> tuple[str, float]:
        """Label and probability for one detected hand of an RGB frame."""
        return self.predict(self.features(make_sample(frame_rgb, hand))[None])[0]
