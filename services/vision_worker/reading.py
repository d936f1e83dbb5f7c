"""Reading the hands found on a frame: a few small steps, each refining every hand's reading in turn.

The landmark classifier reads each hand; two-view pooling averages its reading with the other view's on the frame
before; the appearance classifier's reading of a small hand's pixels is fused in; a command the hand's pixels
contradict is dropped; then the post-rules (the back of the hand, the small-hand floor). Hands placed without
landmarks are read by their pixels alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from services.vision_worker import fusion, roi
from services.vision_worker.classifier import GestureClassifier, best_labels
from services.vision_worker.detector import Found
from services.vision_worker.features import hand_batch, palm_faces_camera
from services.vision_worker.shape_rules import CommandShapes
from services.vision_worker.views import ViewPooler, ViewReading
from shared.vocabulary import FRONT_ONLY, OTHER

if TYPE_CHECKING:
    from services.vision_worker.appearance import AppearanceClassifier

# The landmarks' bounding box runs through the finger tips' centres and the knuckles; a photo's hand box (what the
# appearance classifier was trained on) is drawn around the whole hand: the median ratio of the two on training
# photos, width and height (`bench/landmark_box.py`). The width grows more: the landmarks leave out most of the
# thumb's and the little finger's sides.
LANDMARK_BOX_GROWTH = (1.36, 1.21)


@dataclass(frozen=True, slots=True)
class HandResult:
    """One hand: landmarks normalised to the full frame (x/W, y/H, z/W), as MediaPipe reports them."""

    landmarks: list[tuple[float, float, float]]
    handedness: str
    handedness_score: float
    box_px: tuple[float, float, float, float]  # x, y, w, h in full-frame pixels
    gesture: str
    score: float


@dataclass
class Models:
    """The classifiers the steps read with; either may be swapped while running (a worker takes a new model)."""

    classifier: GestureClassifier
    appearance: AppearanceClassifier | None = None

    def appearance_of(self, rgb: np.ndarray, landmark_boxes: Sequence[roi.Box]) -> np.ndarray:
        """The appearance classifier's probabilities for hands placed by their landmarks (one batch)."""
        assert self.appearance is not None
        crops = np.stack([self.appearance.crop(rgb, grown(b, LANDMARK_BOX_GROWTH)) for b in landmark_boxes])
        return self.appearance.probabilities(crops)


def grown(box: roi.Box, factor: float | tuple[float, float]) -> tuple[float, float, float, float]:
    fx, fy = factor if isinstance(factor, tuple) else (factor, factor)
    w, h = box.w * fx, box.h * fy
    return (box.cx - w / 2.0, box.cy - h / 2.0, w, h)


@dataclass
class Reading:
    """One hand's reading so far."""

    found: Found
    box: roi.Box
    label: str = OTHER
    score: float = 0.0
    probabilities: np.ndarray | None = None  # the landmark classifier's (pooled), where a later step needs them
    appearance: np.ndarray | None = None  # the appearance check's reading of its pixels, pooled over two views
    features: np.ndarray | None = None  # the kz42+z row the landmark classifier read (features.hand_batch)


def reading_features(hands: list[Reading]) -> np.ndarray:
    """(n, N_INPUT) each hand's kz42+z row, computed once per hand and kept on its reading. The drone camera is
    not mirrored; a hand without depth gets the row's no-depth flag."""
    missing = [h for h in hands if h.features is None]
    if missing:
        rows = hand_batch([h.found.points_px if h.found.has_depth else h.found.points_px[:, :2] for h in missing],
                          mirrored=False)
        for h, row in zip(missing, rows, strict=True):
            h.features = row
    return np.stack([h.features for h in hands if h.features is not None])


class ReadingStep(Protocol):
    """One refinement of every hand's reading on a frame; `rgb` is None for landmarks given without a picture."""

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None: ...


class LandmarkClassification:
    """The landmark classifier on kz42 + MediaPipe's depth (features.hand_batch): depth tells the palm from the back
    of the hand; a model that takes kz42 only uses the first 42 values. The drone camera is not mirrored; the
    features flip x to the mirrored convention of the training data."""

    def __init__(self, models: Models, *, pooled: bool, fused: bool) -> None:
        self.models = models
        self.pooled = pooled  # the probabilities are pooled over two views next
        self.fused = fused  # small hands' probabilities are fused with their pixels' next

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None:
        if not hands:
            return
        feats = reading_features(hands)
        classifier = self.models.classifier
        if not (self.pooled or (self.fused and rgb is not None)):
            for h, (label, score) in zip(hands, classifier.predict(feats), strict=True):
                h.label, h.score = label, score
            return
        probs = classifier.probabilities(feats)
        for h, p, (label, score) in zip(hands, probs, best_labels(probs, classifier.labels), strict=True):
            h.probabilities, h.label, h.score = p, label, score


class AppearanceCheck:
    """A command read from landmarks becomes `other` where the appearance classifier gives it less than
    `threshold`: most misreadings are hands whose landmarks came out wrong, and the pixels still show it. Where the
    appearance classifier is fused in, small hands are left out (its say is in their reading already)."""

    def __init__(self, models: Models, threshold: float, *, skip_under_px: float | None) -> None:
        self.models = models
        self.threshold = threshold
        self.skip_under_px = skip_under_px

    def applies(self, box: roi.Box) -> bool:
        return self.skip_under_px is None or box.side >= self.skip_under_px

    def readings(self, boxes: list[roi.Box], rgb: np.ndarray) -> list[np.ndarray | None]:
        """The appearance classifier's reading of every hand the check applies to (None for the others)."""
        checked = [i for i, b in enumerate(boxes) if self.applies(b)]
        out: list[np.ndarray | None] = [None] * len(boxes)
        if checked:
            for row, p in zip(checked, self.models.appearance_of(rgb, [boxes[i] for i in checked]), strict=True):
                out[row] = p
        return out

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None:
        if rgb is None:
            return
        asked = [h for h in hands if h.label != OTHER and self.applies(h.box)]
        if not asked:
            return
        readings = {id(h): h.appearance for h in asked if h.appearance is not None}  # read before, pooled
        unread = [h for h in asked if id(h) not in readings]
        if unread:
            readings.update(zip((id(h) for h in unread), self.models.appearance_of(rgb, [h.box for h in unread]),
                                strict=True))
        assert self.models.appearance is not None
        index = {name: k for k, name in enumerate(self.models.appearance.labels)}
        for h in asked:
            k = index.get(h.label)
            # A command the appearance model has no class for (sideways pointing) is left to the landmarks.
            if k is not None and float(readings[id(h)][k]) < self.threshold:
                h.label = OTHER


class ViewPooling:
    """Two views (services/vision_worker/views.py): each hand's reading, and its appearance check's, averaged with
    the other view's on the frame before. Also picks each frame's view."""

    def __init__(self, models: Models, min_side: float, check: AppearanceCheck | None) -> None:
        self.models = models
        self.pooler = ViewPooler(min_side=min_side)
        self.check = check

    def next_view(self) -> bool:
        return self.pooler.next_view()

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None:
        if not hands:
            self.pooler.pool([])  # the hand must be seen on consecutive frames for its views to pool
            return
        boxes = [h.box for h in hands]
        # Every checked hand is read by appearance wherever its reading can pool (not only those the landmarks read
        # as a command): the next frame's other view needs this one's.
        appearance = (self.check.readings(boxes, rgb)
                      if self.check is not None and rgb is not None and self.pooler.can_pool(boxes)
                      else [None] * len(hands))
        readings = []
        for h, a in zip(hands, appearance, strict=True):
            assert h.probabilities is not None  # kept for the views to pool
            readings.append(ViewReading(h.box, h.probabilities, h.found.mirrored, a))
        pooled = self.pooler.pool(readings)
        probs = np.stack([r.probabilities for r in pooled])
        for h, r, (label, score) in zip(hands, pooled, best_labels(probs, self.models.classifier.labels),
                                        strict=True):
            h.probabilities, h.appearance, h.label, h.score = r.probabilities, r.appearance, label, score

    def reset(self) -> None:
        self.pooler.reset()


class SmallHandFusion:
    """Hands under `small_px`: landmark and appearance probabilities pooled by size (services/vision_worker/fusion.py),
    then the appearance model's floor, as far as that model has a say."""

    def __init__(self, models: Models, *, small_px: float, landmark_weight_at_0px: float, floor: float) -> None:
        self.models = models
        self.small_px = small_px
        self.landmark_weight_at_0px = landmark_weight_at_0px
        self.floor = floor

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None:
        small = [h for h in hands if h.box.side < self.small_px]
        if rgb is None or not small:
            return
        assert self.models.appearance is not None
        p_app = self.models.appearance_of(rgb, [h.box for h in small])
        labels = self.models.classifier.labels
        for h, p in zip(small, p_app, strict=True):
            w = fusion.landmark_weight(h.box.side, self.small_px, self.landmark_weight_at_0px)
            pooled = fusion.fuse(h.probabilities, fusion.to_labels(p, self.models.appearance.labels, labels), w)
            h.label, h.score = fusion.decide(pooled, labels, (1.0 - w) * self.floor)


class BackOfHandRule:
    """A FRONT_ONLY gesture (victory) counts only with the palm towards the camera (features.palm_faces_camera)."""

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None:
        for h in hands:
            if h.label in FRONT_ONLY and palm_faces_camera(h.found.points_px, h.found.handedness) is False:
                h.label = OTHER


class ShapeRule:
    """A command counts only where the hand has that command's own shape (shape_rules.CommandShapes): the landmark
    model reads any hand as the command it looks most like, shapes that no training row shows included."""

    def __init__(self, shapes: CommandShapes | None = None) -> None:
        self.shapes = shapes or CommandShapes()

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None:
        asked = [h for h in hands if h.label != OTHER]
        if not asked:
            return
        feat = reading_features(asked)
        front = np.array([{True: 1, False: 0, None: -1}[palm_faces_camera(h.found.points_px, h.found.handedness)]
                          for h in asked])
        for h, ok in zip(asked, self.shapes.fits(feat, [h.label for h in asked], front), strict=True):
            if not ok:
                h.label = OTHER


class SmallHandFloor:
    """A hand under `small_px` read with less than `floor` is `other`: a hand too small to read surely gives no
    command rather than a wrong one."""

    def __init__(self, floor: float, small_px: float) -> None:
        self.floor = floor
        self.small_px = small_px

    def apply(self, hands: list[Reading], rgb: np.ndarray | None) -> None:
        for h in hands:
            if h.score < self.floor and h.box.side < self.small_px:
                h.label = OTHER


class AppearanceOnly:
    """Hands placed without landmarks (by the visual tracker or the pose): the appearance classifier alone, floored.
    Such a box's size is a guess (a tracker is slow to follow a shrinking hand), so the hand is read at a few sizes
    around it and the most confident reading is kept; the floor still decides."""

    def __init__(self, models: Models, scales: Sequence[float], floor: float) -> None:
        self.models = models
        self.scales = tuple(scales)
        self.floor = floor

    def read(self, boxes: list[roi.Box], rgb: np.ndarray) -> list[HandResult]:
        appearance = self.models.appearance
        assert appearance is not None
        crops = np.stack([appearance.crop(rgb, grown(b, f)) for b in boxes for f in self.scales])
        probs = appearance.probabilities(crops).reshape(len(boxes), len(self.scales), -1)
        hands = []
        for box, per_scale in zip(boxes, probs, strict=True):
            best = per_scale[int(np.argmax(per_scale.max(axis=1)))]
            label, score = fusion.decide(best, appearance.labels, self.floor)
            hands.append(HandResult(landmarks=[], handedness="unknown", handedness_score=0.0, box_px=box.as_tuple(),
                                    gesture=label, score=score))
        return hands


class HandReader:
    """Reads a frame's hands through its steps in order; the largest hand first."""

    def __init__(self, models: Models, steps: Sequence[ReadingStep], views: ViewPooling | None = None,
                 by_appearance: AppearanceOnly | None = None) -> None:
        self.models = models
        self.steps = list(steps)
        self.views = views
        self.by_appearance = by_appearance  # reads the boxes placed without landmarks (None: they are not read)

    def next_view(self) -> bool:
        """Whether the next frame is read mirrored; once per frame, before its hands are read."""
        return self.views.next_view() if self.views is not None else False

    def read(self, found: list[Found], image_size: tuple[int, int], rgb: np.ndarray | None) -> list[HandResult]:
        hands = [Reading(f, roi.box_from_points(f.points_px[:, :2])) for f in found]
        for step in self.steps:
            step.apply(hands, rgb)
        results = [HandResult(landmarks=[(float(x), float(y), float(z))
                                         for x, y, z in roi.frame_px_to_norm(h.found.points_px, image_size)],
                              handedness=h.found.handedness, handedness_score=h.found.handedness_score,
                              box_px=h.box.as_tuple(), gesture=h.label, score=h.score) for h in hands]
        # The largest hand first: with several in view, the nearest one is most likely the operator's.
        results.sort(key=lambda h: h.box_px[2] * h.box_px[3], reverse=True)
        return results

    def read_boxes(self, boxes: list[roi.Box], rgb: np.ndarray) -> list[HandResult]:
        """Boxes placed without landmarks, where the pipeline reads them (else none)."""
        return self.by_appearance.read(boxes, rgb) if self.by_appearance is not None and boxes else []

    def reset(self) -> None:
        if self.views is not None:
            self.views.reset()
