"""The samples the compared methods train and are scored on, from one MediaPipe pass shared by every method.

- photos/ and photos_wide/: landmarks from `dataset.extract_photo_landmarks` (the cascade of `dataset.prepare_crop`
  preparations `skyhand eval photos` uses, cached by photo hash); the crop is cut from the prepared image the
  landmarks were found in.
- scenes/ (range protocol of `evaluate.eval_range`): each scene box at each distance is rescaled into a 1280×720
  frame with `evaluate.range_scale` / `evaluate.range_frame`, JPEG-encoded at q70 and run once through the project's
  HandPipeline (whole frame, no ROI tracking, two hands); every hand found is kept (landmarks, box, crop of the
  decoded frame, the pipeline's own gesture) and cached, so every method is scored on the same detections.
"""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from offline import dataset as ds
from offline import evaluate as ev
from offline.methods.base import Hand, HandSample, make_sample
from offline.methods.render import CROP_PAD, CROP_SIZE
from shared.vocabulary import gesture_of_hagrid


def prep_geometry(hand_px: int, pad: float) -> tuple[float, float]:
    """Side of a square prepared image of `dataset.prepare_crop` and the centre of the photo inside it."""
    b = round(pad * hand_px)
    return hand_px + 2 * b, hand_px / 2 + b


def prep_attempt(points_px: np.ndarray) -> int:
    """Which PREP_CASCADE attempt a cached landmark set was found in (the cache stores points, not the attempt).

    The photo sits in the middle of its prepared image, and the three attempts put that middle at 150, 200 and 80 px:
    the landmarks' centre tells them apart.
    """
    c = np.asarray(points_px, dtype=np.float64)[:, :2].mean(axis=0)
    dists = [np.hypot(*(c - prep_geometry(h, p)[1])) for h, p in ds.PREP_CASCADE]
    return int(np.argmin(dists))


def photo_sample(bgr: np.ndarray, points_px: np.ndarray, crop_size: int = CROP_SIZE,
                 pad: float = CROP_PAD) -> HandSample:
    hand_px, prep_pad = ds.PREP_CASCADE[prep_attempt(points_px)]
    rgb = cv2.cvtColor(ds.prepare_crop(bgr, hand_px, prep_pad), cv2.COLOR_BGR2RGB)
    return make_sample(rgb, Hand.from_points(points_px), crop_size, pad)


@dataclass
class PhotoSet:
    """Photos with the landmarks of the shared detection; `samples[i]` is None where no hand was found."""

    hashes: list[str]
    classes: list[str]
    splits: list[str]
    samples: list[HandSample | None]

    @property
    def truths(self) -> list[str]:
        return [gesture_of_hagrid(c) for c in self.classes]


def extract(photos: Sequence[ds.Photo], cache_file: Path, task: Path | None, progress: bool) -> dict[str, np.ndarray]:
    return ds.extract_photo_landmarks(photos, cache_file, task, progress=progress)


def photo_set(photos: Sequence[ds.Photo], extracted: dict[str, np.ndarray], select: Sequence[int],
              progress: bool = True) -> PhotoSet:
    """Samples (landmarks + crop) for the photos at `select` (indices into `photos` and `extracted`)."""
    from tqdm import tqdm

    samples: list[HandSample | None] = []
    for i in tqdm(select, desc="hand crops", unit="photo", file=sys.stderr, disable=not progress, leave=False):
        if not extracted["found"][i]:
            samples.append(None)
            continue
        bgr = cv2.imdecode(np.frombuffer(photos[i].path.read_bytes(), np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot decode {photos[i].path}")
        samples.append(photo_sample(bgr, extracted["points"][i]))
    return PhotoSet([str(extracted["hash"][i]) for i in select], [str(extracted["cls"][i]) for i in select],
                    [str(extracted["split"][i]) for i in select], samples)


# -- range protocol ----------------------------------------------------------------------------------------------


@dataclass
class RangeDetections:
    """Every hand the pipeline found in every range frame. Trial t (one scene box at one distance) owns hands
    first[t] : first[t] + count[t]."""

    distance: np.ndarray  # (k,) float
    truth: np.ndarray  # (k,) str
    centre: np.ndarray  # (k, 2) labelled box centre in the frame
    box_h: np.ndarray  # (k,) labelled box height in the frame
    first: np.ndarray  # (k,) int
    count: np.ndarray  # (k,) int
    points: np.ndarray  # (m, 21, 3) frame pixels (z scaled like x)
    boxes: np.ndarray  # (m, 4)
    crops: np.ndarray  # (m, S, S, 3) uint8 RGB
    pipe_gesture: np.ndarray  # (m,) str: what the pipeline itself said (production model)
    pipe_score: np.ndarray  # (m,)
    skipped: dict[float, int] = field(default_factory=dict)
    pipe_model: str = ""  # hash of the production model that gave pipe_gesture

    def samples(self) -> list[HandSample]:
        return [HandSample(p, c) for p, c in zip(self.points, self.crops, strict=True)]

    def save(self, path: Path, key: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        sk = sorted(self.skipped)
        np.savez_compressed(path, key=np.array(key), distance=self.distance, truth=self.truth, centre=self.centre,
                            box_h=self.box_h, first=self.first, count=self.count, points=self.points,
                            boxes=self.boxes, crops=self.crops, pipe_gesture=self.pipe_gesture,
                            pipe_score=self.pipe_score, skipped_d=np.array(sk, dtype=np.float64),
                            skipped_n=np.array([self.skipped[d] for d in sk], dtype=np.int64),
                            pipe_model=np.array(self.pipe_model))

    @classmethod
    def load(cls, path: Path, key: str) -> RangeDetections | None:
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            skipped = {float(d): int(n) for d, n in zip(z["skipped_d"], z["skipped_n"], strict=True)}
            return cls(distance=z["distance"], truth=z["truth"], centre=z["centre"], box_h=z["box_h"],
                       first=z["first"], count=z["count"], points=z["points"], boxes=z["boxes"], crops=z["crops"],
                       pipe_gesture=z["pipe_gesture"], pipe_score=z["pipe_score"], skipped=skipped,
                       pipe_model=str(z["pipe_model"]))


def range_key(boxes: Sequence[ds.SceneBox], distances: Sequence[float], task: Path, crop_size: int,
              pad: float, located: bool = False) -> str:
    h = hashlib.sha256()
    h.update(task.read_bytes())
    for b in boxes:
        h.update(f"{b.image.name},{b.hagrid_class},{b.box}".encode())
    h.update(repr((list(distances), ev.FRAME_W, ev.FRAME_H, ev.FOCAL_PX, ev.FIST_HEIGHT_M, ev.HAND_HEIGHT_M,
                   ev.MAX_UPSCALE, ev.JPEG_QUALITY, crop_size, pad,
                   "num_hands=2,xyz,roi=" + ("hint" if located else "off"))).encode())
    return h.hexdigest()[:16]


def detect_range(boxes: Sequence[ds.SceneBox], distances: Sequence[float], task: Path | None,
                 crop_size: int = CROP_SIZE, pad: float = CROP_PAD, progress: bool = True,
                 located: bool = False) -> RangeDetections:
    """Run evaluate.eval_range's frames through the pipeline once and keep every hand found.

    located=False is the range protocol (whole frame). located=True tells the pipeline where the hand is, through
    its own `track_hint` (as a person detector would): only the ROI window around the labelled box is searched
    (roi.roi_window: 3× the box, at least 256 px, full resolution) — an upper bound that isolates the classifier
    from the whole-frame detector's range limit.
    """
    from tqdm import tqdm

    from services.vision_worker.pipeline import HandPipeline

    dist: list[float] = []
    truth: list[str] = []
    centre: list[tuple[float, float]] = []
    box_h: list[float] = []
    first: list[int] = []
    count: list[int] = []
    points: list[np.ndarray] = []
    hboxes: list[tuple[float, float, float, float]] = []
    crops: list[np.ndarray] = []
    gest: list[str] = []
    gscore: list[float] = []
    skipped = {float(d): 0 for d in distances}
    desc = "range frames, hand located (MediaPipe)" if located else "range frames (MediaPipe)"
    scenes = tqdm(boxes, desc=desc, unit="box", file=sys.stderr, disable=not progress)
    with HandPipeline.composed(task, num_hands=2, roi_tracking=located) as pipe:
        for frame in ev.range_samples(scenes, [float(d) for d in distances], skipped):
            if located:
                pipe.reset()
                pipe.track_hint([frame.box_px])
            r = pipe.process_jpeg(frame.jpeg)
            rgb = cv2.imdecode(np.frombuffer(frame.jpeg, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
            if rgb is None:
                raise RuntimeError("a range frame could not be decoded")
            dist.append(frame.distance_m)
            truth.append(frame.scene.label)
            centre.append(frame.centre)
            box_h.append(frame.box_px[3])
            first.append(len(points))
            count.append(len(r.hands))
            for hr in r.hands:
                hand = Hand.from_result(hr, (ev.FRAME_W, ev.FRAME_H))
                smp = make_sample(rgb, hand, crop_size, pad)
                points.append(smp.points_px)
                hboxes.append(hand.box_px)
                crops.append(smp.crop)
                gest.append(hr.gesture)
                gscore.append(hr.score)
        model_hash = pipe.classifier.model_hash
    m = len(points)
    return RangeDetections(
        distance=np.array(dist, dtype=np.float64), truth=np.array(truth, dtype=str),
        centre=np.array(centre, dtype=np.float64).reshape(-1, 2), box_h=np.array(box_h, dtype=np.float64),
        first=np.array(first, dtype=np.int64), count=np.array(count, dtype=np.int64),
        points=np.array(points, dtype=np.float64).reshape(m, 21, 3),
        boxes=np.array(hboxes, dtype=np.float64).reshape(m, 4),
        crops=np.array(crops, dtype=np.uint8).reshape(m, crop_size, crop_size, 3),
        pipe_gesture=np.array(gest, dtype=str),
        pipe_score=np.array(gscore, dtype=np.float64), skipped=skipped, pipe_model=model_hash,
    )


@dataclass(frozen=True)
class Prediction:
    """What evaluate.nearest_hand reads of a hand: its box and one method's prediction for it."""

    box_px: tuple[float, float, float, float]
    gesture: str
    score: float


def range_predictions(det: RangeDetections, hand_preds: Sequence[tuple[str, float]]) -> tuple[list[str], list[float]]:
    """Per trial: the prediction for the hand nearest the labelled box (evaluate.nearest_hand), or none."""
    preds, scores = [], []
    for t in range(len(det.truth)):
        a, n = int(det.first[t]), int(det.count[t])
        hands = [Prediction(tuple(det.boxes[i]), hand_preds[i][0], hand_preds[i][1]) for i in range(a, a + n)]
        g, s = ev.nearest_hand(hands, (float(det.centre[t, 0]), float(det.centre[t, 1])), float(det.box_h[t]))
        preds.append(g)
        scores.append(s)
    return preds, scores
