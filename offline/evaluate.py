"""`skyhand eval {landmarks,photos,range}`: recognition measured on real people, in the layouts of the shared data
(`skyhand eval open-set` is offline/openset.py).

Every command prints a table and, as its last line, `key=value` pairs (accuracy, macro_f1, false_action_rate, n, …);
`--json OUT` writes the same plus per-class precision/recall and the confusion matrix, and a confusion-matrix PNG
next to it (OUT with .png).

Scoring rules (the contract of issue 3):
- Class mapping: HaGRID palm, stop → open_palm; fist → fist; like → thumbs_up; dislike → thumbs_down;
  one → pointing_up; peace → victory; every other class, none and no_gesture → other.
- Landmarks CSV: `target`, `unknown` rows skipped. point_left_user / point_right_user are the project's own classes;
  `pointing_any` (a pointer whose direction the source does not give) counts as right when the prediction is any of
  the three pointing classes (pointing_up, point_left_user, point_right_user). It is a truth row of the confusion
  matrix but not a class of macro-F1 (nothing can predict it).
- "none" (no hand found) is a prediction: wrong for a command, a correct rejection for a non-command (other).
- false_action_rate = share of all samples whose prediction is a command (not other/none) that is not the right
  one: a command read as another command, or a non-command read as a command. A missed command is no false action.
- `..._conf0.6` figures: predictions below the commander's confidence floor (0.6) count as no action.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import re
import sys
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, Protocol, TypeVar

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from offline import dataset as ds
from offline.dataset import POINTING_ANY, DataError
from services.vision_worker.classifier import ModelError
from services.vision_worker.pipeline_config import PIPELINES
from services.vision_worker.ranging import FIST_LENGTH_M, HAND_LENGTH_M, focal_px
from shared.jpeg import restart_every_row
from shared.vocabulary import GESTURES, NO_HAND, NON_COMMANDS, OTHER, POINTING

if TYPE_CHECKING:  # annotations only: the pipeline and classifier are imported where they are used
    from services.vision_worker.classifier import GestureClassifier
    from services.vision_worker.pipeline import HandPipeline

CONF_FLOOR = 0.6
THRESHOLDS = (0.0, 0.5, 0.6, 0.7, 0.8, 0.9)

# Range protocol: the DJI Tello camera, 1280×720 with 82.6° horizontal field of view, unless --camera says otherwise.
FRAME_W, FRAME_H = 1280, 720
HFOV_DEG = 82.6
FOCAL_PX = focal_px(FRAME_W, HFOV_DEG)
FIST_HEIGHT_M = FIST_LENGTH_M
HAND_HEIGHT_M = HAND_LENGTH_M
MAX_UPSCALE = 3.0
JPEG_QUALITY = ds.RANGE_JPEG_QUALITY
DEFAULT_DISTANCES = (1, 2, 3, 4, 5, 6, 8, 10, 12, 15)




class Camera(BaseModel):
    """The camera the range protocol renders for: the hand's pixel size follows its focal length W/2/tan(HFOV/2)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    width: int = Field(FRAME_W, gt=0, le=8192)
    height: int = Field(FRAME_H, gt=0, le=8192)
    hfov_deg: float = Field(HFOV_DEG, gt=0.0, lt=180.0)

    @property
    def focal_px(self) -> float:
        return focal_px(self.width, self.hfov_deg)

    @property
    def name(self) -> str:
        """WIDTHxHEIGHT@HFOV, as --camera takes it."""
        return f"{self.width}x{self.height}@{self.hfov_deg:g}"

    @property
    def short(self) -> str:
        """720p, 1080p, 4k for the usual sizes at the Tello's field of view, else the full name (for key=value keys)."""
        label = {(1280, 720): "720p", (1920, 1080): "1080p", (3840, 2160): "4k"}.get((self.width, self.height))
        if label is None:
            return f"{self.width}x{self.height}" + ("" if self.hfov_deg == HFOV_DEG else f"at{self.hfov_deg:g}")
        return label if self.hfov_deg == HFOV_DEG else f"{label}at{self.hfov_deg:g}"


TELLO = Camera()
_CAMERA = re.compile(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*(?:@\s*([0-9]*\.?[0-9]+)\s*)?")


def parse_camera(text: str) -> Camera:
    """WIDTHxHEIGHT[@HFOV] (pixels, horizontal field of view in degrees; the Tello's 82.6° when left out)."""
    m = _CAMERA.fullmatch(text)
    if m is None:
        raise ValueError(f"a camera is WIDTHxHEIGHT[@HFOV], e.g. 1920x1080@82.6, not {text!r}")
    width, height = int(m.group(1)), int(m.group(2))
    hfov = float(m.group(3)) if m.group(3) else HFOV_DEG
    if not (0 < width <= 8192 and 0 < height <= 8192):
        raise ValueError(f"a camera of 1 to 8192 px a side, not {width}x{height}")
    if not 0.0 < hfov < 180.0:
        raise ValueError(f"a horizontal field of view between 0 and 180°, not {hfov:g}")
    return Camera(width=width, height=height, hfov_deg=hfov)


def camera_arg(text: str) -> Camera:
    try:
        return parse_camera(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# -- metric maths -------------------------------------------------------------------------------------------------


def is_correct(truth: str, pred: str) -> bool:
    if truth == POINTING_ANY:
        return pred in POINTING
    if truth == OTHER:
        return pred in NON_COMMANDS
    return truth == pred


def is_false_action(truth: str, pred: str) -> bool:
    """The drone would do something other than intended: it acts (a command) and that command is not the right one."""
    return pred not in NON_COMMANDS and not is_correct(truth, pred)


def gate(preds: Sequence[str], scores: Sequence[float] | np.ndarray, floor: float) -> list[str]:
    """Predictions below the confidence floor become "no action" (what the commander does with them)."""
    return [p if (p == NO_HAND or s >= floor) else OTHER for p, s in zip(preds, scores, strict=True)]


def _effective(truth: str, pred: str) -> tuple[str, str]:
    """Truth/prediction pair for per-class figures: no hand = other; a pointing_any row takes the pointing class
    predicted for it (it is right by definition)."""
    p = OTHER if pred == NO_HAND else pred
    t = p if (truth == POINTING_ANY and p in POINTING) else truth
    return t, p


def score(truths: Sequence[str], preds: Sequence[str], scores: Sequence[float] | np.ndarray | None = None) -> dict:
    """All figures for one evaluation: overall, per class, confusion matrix, and the confidence-floor table."""
    if len(truths) != len(preds):
        raise ValueError("truths and predictions differ in length")
    n = len(truths)
    sc = np.ones(n) if scores is None else np.asarray(scores, dtype=np.float64)
    correct = np.array([is_correct(t, p) for t, p in zip(truths, preds, strict=True)], dtype=bool)
    false_act = np.array([is_false_action(t, p) for t, p in zip(truths, preds, strict=True)], dtype=bool)
    eff = [_effective(t, p) for t, p in zip(truths, preds, strict=True)]
    per_class: dict[str, dict[str, float | int]] = {}
    f1s: list[float] = []
    # User classes (skyhand train --extra) are classes too, after the project's own.
    user = sorted({c for c in (*truths, *preds) if c not in GESTURES and c not in (POINTING_ANY, NO_HAND)})
    labels = (*GESTURES, *user)
    for c in labels:
        tp = sum(1 for t, p in eff if t == c and p == c)
        support = sum(1 for t, _ in eff if t == c)
        predicted = sum(1 for _, p in eff if p == c)
        precision = tp / predicted if predicted else 0.0
        recall = tp / support if support else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        per_class[c] = {"precision": round(precision, 4), "recall": round(recall, 4), "f1": round(f1, 4),
                        "support": support, "predicted": predicted}
        if support:
            f1s.append(f1)
    truth_names = [c for c in (*labels, POINTING_ANY) if c in set(truths)]
    pred_names = [*labels, NO_HAND]
    cm = np.zeros((len(truth_names), len(pred_names)), dtype=np.int64)
    ti = {c: i for i, c in enumerate(truth_names)}
    pi = {c: i for i, c in enumerate(pred_names)}
    for t, p in zip(truths, preds, strict=True):
        cm[ti[t], pi[p]] += 1
    overall: dict[str, float | int | None] = {
        "accuracy": round(float(correct.mean()), 4) if n else None,
        "macro_f1": round(float(np.mean(f1s)), 4) if f1s else None,
        "false_action_rate": round(float(false_act.mean()), 4) if n else None,
        "n": n,
        "no_hand": int(sum(p == NO_HAND for p in preds)),
    }
    cmd = np.array([t != OTHER for t in truths])
    other = ~cmd
    overall["commands_read_right"] = round(float(correct[cmd].mean()), 4) if cmd.any() else None
    overall["other_read_as_command"] = round(float(false_act[other].mean()), 4) if other.any() else None
    table = []
    for floor in THRESHOLDS:
        g = gate(preds, sc, floor)
        c2 = np.array([is_correct(t, p) for t, p in zip(truths, g, strict=True)])
        f2 = np.array([is_false_action(t, p) for t, p in zip(truths, g, strict=True)])
        table.append({"min_score": floor, "accuracy": round(float(c2.mean()), 4) if n else None,
                      "false_action_rate": round(float(f2.mean()), 4) if n else None,
                      "commands_read_right": round(float(c2[cmd].mean()), 4) if cmd.any() else None})
        if floor == CONF_FLOOR:
            overall[f"accuracy_conf{CONF_FLOOR}"] = table[-1]["accuracy"]
            overall[f"false_action_rate_conf{CONF_FLOOR}"] = table[-1]["false_action_rate"]
    return {
        "overall": overall,
        "per_class": per_class,
        "confusion": {"truth": truth_names, "pred": pred_names, "matrix": cm.tolist()},
        "thresholds": table,
        "calibration": calibration(correct, sc),
    }


def calibration(correct: np.ndarray, scores: np.ndarray, bins: int = 5) -> list[dict]:
    """Accuracy per score bin: a calibrated score of 0.7 is right about 70 % of the time."""
    out = []
    edges = np.linspace(0.0, 1.0, bins + 1)
    for lo, hi in itertools.pairwise(edges):
        sel = (scores >= lo) & ((scores < hi) if hi < 1.0 else (scores <= hi))
        if sel.any():
            out.append({"score": f"{lo:.1f}-{hi:.1f}", "n": int(sel.sum()),
                        "mean_score": round(float(scores[sel].mean()), 3),
                        "accuracy": round(float(correct[sel].mean()), 3)})
    return out


def format_value(v: object) -> str:
    if v is None:
        return "nan"
    if isinstance(v, float):
        return f"{v:.4f}"
    return str(v)


def summary_line(report: dict, extra: dict[str, object] | None = None) -> str:
    o = report["overall"]
    keys = ["accuracy", "macro_f1", "false_action_rate", "n", f"accuracy_conf{CONF_FLOOR}",
            f"false_action_rate_conf{CONF_FLOOR}", "no_hand"]
    parts = [f"{k}={format_value(o.get(k))}" for k in keys]
    parts += [f"{k}={format_value(v)}" for k, v in (extra or {}).items()]
    return " ".join(parts)


def format_table(report: dict) -> str:
    lines = [f"{'class':<18}{'precision':>10}{'recall':>8}{'f1':>8}{'support':>9}"]
    for name, s in report["per_class"].items():
        if s["support"] or s["predicted"]:
            lines.append(f"{name:<18}{s['precision']:>10.3f}{s['recall']:>8.3f}{s['f1']:>8.3f}{s['support']:>9d}")
    cm = report["confusion"]
    short = [p[:7] for p in cm["pred"]]
    lines.append("confusion (rows truth, columns prediction):")
    lines.append(f"{'':<18}" + "".join(f"{s:>8}" for s in short))
    for t, row in zip(cm["truth"], cm["matrix"], strict=True):
        lines.append(f"{t:<18}" + "".join(f"{v:>8d}" for v in row))
    lines.append("min score  accuracy  false_action_rate  commands_read_right")
    for r in report["thresholds"]:
        lines.append(f"{r['min_score']:>9.1f}  {format_value(r['accuracy']):>8}  "
                     f"{format_value(r['false_action_rate']):>17}  {format_value(r['commands_read_right']):>19}")
    return "\n".join(lines)


def write_outputs(report: dict, json_path: Path | None, title: str) -> None:
    if json_path is None:
        return
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    plot_confusion(report["confusion"], json_path.with_suffix(".png"), title)


def plot_confusion(cm: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = np.asarray(cm["matrix"], dtype=np.float64)
    rows = m.sum(axis=1, keepdims=True)
    frac = np.divide(m, rows, out=np.zeros_like(m), where=rows > 0)
    fig, ax = plt.subplots(figsize=(1.0 + 0.75 * len(cm["pred"]), 1.2 + 0.6 * len(cm["truth"])))
    ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(cm["pred"])), cm["pred"], rotation=45, ha="right")
    ax.set_yticks(range(len(cm["truth"])), cm["truth"])
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            if m[i, j]:
                ax.text(j, i, f"{int(m[i, j])}", ha="center", va="center", fontsize=8,
                        color="white" if frac[i, j] > 0.5 else "black")
    ax.set_xlabel("prediction")
    ax.set_ylabel("truth")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- model loading -----------------------------------------------------------------------------------------------


def load_classifier(model: Path | None) -> GestureClassifier:
    from services.vision_worker.classifier import GestureClassifier

    return GestureClassifier(model)


def open_pipeline(model: Path | None, task: Path | None, num_hands: int,
                  pipeline: str = "whole-frame", appearance_model: Path | None = None,
                  search_width: int | None = None, shape_rule: bool = True) -> HandPipeline:
    from services.vision_worker.pipeline import HandPipeline
    from services.vision_worker.pipeline_config import pipeline_spec

    changes: dict[str, Path | int | bool] = {} if shape_rule else {"shape_rule": False}
    if search_width is not None:
        changes["search_width"] = search_width
    if appearance_model is not None:
        if not pipeline_spec(pipeline).appearance:
            raise ValueError(f"--appearance-model: pipeline {pipeline!r} uses no appearance classifier")
        changes["appearance"] = appearance_model
    return HandPipeline.named(pipeline, task, load_classifier(model), num_hands=num_hands, **changes)


def model_info(clf: GestureClassifier) -> dict:
    return {"path": str(clf.model_path), "model_hash": clf.model_hash}


# -- what each command scores, and how ------------------------------------------------------------------------
#
# The defaults are the command line's: `skyhand eval` builds these from its flags (eval_params), and a bench or a
# test that calls eval_* directly builds them the same way.


class _Eval(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    command: ClassVar[str]
    model: Path | None = None  # the gesture ONNX; None: models/ of the project

    @property
    def source(self) -> Path:
        raise NotImplementedError


class LandmarksEval(_Eval):
    """`skyhand eval landmarks`: a landmarks_kz42 CSV scored by one model, or by the fold models of `cv`."""

    command: ClassVar[str] = "landmarks"
    csv: Path
    exclude_inconsistent: bool = False
    cv: Path | None = None  # fold models from `skyhand train`: each row scored by the one that never saw its group

    @property
    def source(self) -> Path:
        return self.csv


class PhotosEval(_Eval):
    """`skyhand eval photos`: DIR/<class>/*.jpg hand crops through the pipeline."""

    command: ClassVar[str] = "photos"
    photos: Path
    task: Path | None = None  # hand_landmarker.task; None: models/
    limit_per_class: int = Field(default=0, ge=0)  # 0: every photo
    seed: int = 0  # of the draw of limit_per_class photos
    frames: int = Field(default=3, ge=1)  # each photo shown as a still stream of this many frames, the last scored
    include_training: bool = False  # also the photos the model trained on
    shape_rule: bool = True  # the pipeline's shape rule (PipelineSpec.shape_rule); False: off, as before it
    quiet: bool = False

    @property
    def source(self) -> Path:
        return self.photos


class RangeEval(_Eval):
    """`skyhand eval range`: the scenes layout on the range protocol."""

    command: ClassVar[str] = "range"
    scenes: Path
    distances: tuple[float, ...] = DEFAULT_DISTANCES
    task: Path | None = None
    num_hands: int = 2
    pipeline: str = "whole-frame"
    frames: int = Field(default=1, ge=1)
    appearance_model: Path | None = None  # for the pipelines that use one; None: models/
    camera: Camera = TELLO
    search_width: int | None = None  # the pipeline's search image width (pipeline_config.py); None: the pipeline's
    quiet: bool = False

    @field_validator("pipeline")
    @classmethod
    def _known_pipeline(cls, name: str) -> str:
        if name not in PIPELINES:
            raise ValueError(f"unknown pipeline {name!r}; choose from {', '.join(PIPELINES)}")
        return name

    @property
    def source(self) -> Path:
        return self.scenes


EvalParams = LandmarksEval | PhotosEval | RangeEval


def eval_params(args: argparse.Namespace) -> EvalParams:
    """The parameters of `skyhand eval`'s parsed command line."""
    if args.what == "landmarks":
        return LandmarksEval(csv=args.csv, model=args.model, exclude_inconsistent=args.exclude_inconsistent,
                             cv=args.cv)
    if args.what == "photos":
        if args.limit_per_class < 0:
            raise DataError("--limit-per-class must be 0 (all) or positive")
        return PhotosEval(photos=args.dir, model=args.model, task=args.task, limit_per_class=args.limit_per_class,
                          seed=args.seed, frames=args.frames, include_training=args.include_training,
                          shape_rule=not args.no_shape_rule, quiet=args.quiet)
    return RangeEval(scenes=args.dir, model=args.model, distances=tuple(args.distances), task=args.task,
                     num_hands=args.num_hands, pipeline=args.pipeline, frames=args.frames,
                     appearance_model=args.appearance_model, camera=args.camera, quiet=args.quiet)


def _default(params: type[BaseModel], name: str) -> object:
    return params.model_fields[name].default


# -- landmarks ---------------------------------------------------------------------------------------------------


def eval_landmarks(params: LandmarksEval) -> dict:
    rows = ds.read_landmarks_csv(params.csv, allow_new_labels=True, exclude_inconsistent=params.exclude_inconsistent)
    if len(rows.target) == 0:
        raise DataError(f"{params.csv} has no scorable rows (all unknown?)")
    preds = np.empty(len(rows.target), dtype=object)
    scores = np.zeros(len(rows.target))
    models: list[dict] = []
    if params.cv is not None:
        # Each row is scored by the fold model that did not train on its group (person-disjoint).
        folds = sorted(p for p in params.cv.glob("fold*") if (p / "heldout_groups.json").is_file())
        if not folds:
            raise DataError(f"{params.cv} has no fold*/heldout_groups.json (write them with `skyhand train`)")
        done = np.zeros(len(rows.target), dtype=bool)
        for fdir in folds:
            groups = json.loads((fdir / "heldout_groups.json").read_text())
            sel = np.isin(rows.group, groups) & ~done
            if not sel.any():
                continue
            clf = load_classifier(fdir / "gesture_classifier.onnx")
            models.append({**model_info(clf), "heldout_groups": groups})
            for (label, s), i in zip(clf.predict(rows.x[sel]), np.nonzero(sel)[0], strict=True):
                preds[i], scores[i] = label, s
            done |= sel
        if not done.all():
            missing = sorted(set(rows.group[~done].tolist()))
            raise DataError(f"groups {missing} are held out by no fold model in {params.cv}")
    else:
        clf = load_classifier(params.model)
        models.append(model_info(clf))
        for row, (label, s) in enumerate(clf.predict(rows.x)):
            preds[row], scores[row] = label, s
    report = score(list(rows.target), list(preds), scores)
    report.update({"command": "landmarks", "input": str(params.csv), "models": models, "skipped_rows": rows.skipped})
    groups = sorted(set(rows.group.tolist()))
    report["per_group_accuracy"] = {
        g: round(float(np.mean([is_correct(t, p) for t, p in zip(rows.target[rows.group == g],
                                                                  preds[rows.group == g], strict=True)])), 4)
        for g in groups
    }
    return report


# -- photos ------------------------------------------------------------------------------------------------------


def classify_photo(pipeline: HandPipeline, bgr: np.ndarray, frames: int = 3) -> tuple[str, float, int]:
    """Run the pipeline on the prepared crop (dataset.PREP_CASCADE, first attempt that finds a hand), shown as a
    still stream of `frames` frames and scored on the last. With two views (services/vision_worker/views.py) 3
    frames are read as taken, mirrored, as taken: the last, scored, pools the mirror view of the one before."""
    for attempt, (hand_px, pad) in enumerate(ds.PREP_CASCADE):
        prepared = ds.prepare_crop(bgr, hand_px, pad)
        pipeline.reset()
        for _ in range(frames):
            r = pipeline.process_bgr(prepared)
        if r.hands:
            return r.gesture, r.score, attempt
    return NO_HAND, 0.0, -1


def training_photo_hashes(model_path: Path) -> set[str]:
    f = model_path.with_name(ds.TRAIN_PHOTOS_FILE)
    if not f.is_file():
        return set()
    return {line.strip() for line in f.read_text().splitlines() if line.strip()}


def eval_photos(params: PhotosEval) -> dict:
    from tqdm import tqdm

    photos = ds.list_photos(params.photos)
    pipeline = open_pipeline(params.model, params.task, num_hands=1, shape_rule=params.shape_rule)
    trained = set() if params.include_training else training_photo_hashes(pipeline.classifier.model_path)
    kept: list[tuple[ds.Photo, bytes]] = []
    excluded = 0
    for ph in photos:
        data = ph.path.read_bytes()
        if ds.content_hash(data)[:12] in trained:
            excluded += 1
            continue
        kept.append((ph, data))
    if excluded:
        print(f"left out {excluded} photos the model was trained on (--include-training scores them)", file=sys.stderr)
    if params.limit_per_class:
        rng = np.random.default_rng(params.seed)
        by: dict[str, list[tuple[ds.Photo, bytes]]] = {}
        for item in kept:
            by.setdefault(item[0].hagrid_class, []).append(item)
        kept = []
        for c in sorted(by):
            items = by[c]
            take = sorted(rng.choice(len(items), min(params.limit_per_class, len(items)), replace=False))
            kept += [items[i] for i in take]
    if not kept:
        raise DataError(f"no photos left to score in {params.photos}")
    truths, preds, scores, attempts, classes = [], [], [], [], []
    with pipeline:
        for ph, data in tqdm(kept, desc="photos", unit="photo", file=sys.stderr, disable=params.quiet):
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise DataError(f"{ph.path} is not a readable image")
            g, s, a = classify_photo(pipeline, img, params.frames)
            truths.append(ph.label)
            preds.append(g)
            scores.append(s)
            attempts.append(a)
            classes.append(ph.hagrid_class)
    report = score(truths, preds, scores)
    report.update({"command": "photos", "input": str(params.photos), "models": [model_info(pipeline.classifier)],
                   "excluded_training_photos": excluded, "preparation": ds.PREP_KEY,
                   "limit_per_class": params.limit_per_class, "seed": params.seed, "frames_per_photo": params.frames})
    cls = np.array(classes)
    report["per_hagrid_class"] = {
        c: {"n": int((cls == c).sum()),
            "accuracy": round(float(np.mean([is_correct(t, p) for t, p, k in zip(truths, preds, classes, strict=True)
                                             if k == c])), 4),
            "no_hand": int(sum(1 for p, k in zip(preds, classes, strict=True) if k == c and p == NO_HAND)),
            "predictions": {p: int(sum(1 for q, k in zip(preds, classes, strict=True) if k == c and q == p))
                            for p in sorted(set(preds))}}
        for c in sorted(set(classes))
    }
    return report


# -- range -------------------------------------------------------------------------------------------------------


def real_height_m(hagrid_class: str) -> float:
    return FIST_HEIGHT_M if hagrid_class == "fist" else HAND_HEIGHT_M


def range_scale(box_h_px: float, hagrid_class: str, distance_m: float, camera: Camera = TELLO) -> float:
    """Factor that gives the hand box the pixel height it would have at `distance_m` on `camera` (the Tello's)."""
    return (camera.focal_px * real_height_m(hagrid_class) / distance_m) / box_h_px


def range_frame(image: np.ndarray, box: tuple[float, float, float, float], scale: float,
                camera: Camera = TELLO) -> tuple[np.ndarray, tuple[float, float]]:
    """The whole image scaled by `scale` in a black frame of the camera's size (1280×720 by default), and where
    the box centre lands in it.

    Per axis: an image no larger than the frame is centred; a larger one is cropped to a window centred on the
    hand box centre (parts of that window outside the image stay black).
    """
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    h0, w0 = image.shape[:2]
    w1, h1 = max(1, round(w0 * scale)), max(1, round(h0 * scale))
    img = cv2.resize(image, (w1, h1), interpolation=interp)
    bx, by = (box[0] + box[2] / 2) * w1 / w0, (box[1] + box[3] / 2) * h1 / h0
    fw, fh = camera.width, camera.height
    frame = np.zeros((fh, fw, 3), dtype=np.uint8)
    # Offset of the image's origin in the frame, per axis.
    ox = (fw - w1) // 2 if w1 <= fw else round(fw / 2 - bx)
    oy = (fh - h1) // 2 if h1 <= fh else round(fh / 2 - by)
    fx0, fy0 = max(0, ox), max(0, oy)
    fx1, fy1 = min(fw, ox + w1), min(fh, oy + h1)
    if fx1 > fx0 and fy1 > fy0:
        frame[fy0:fy1, fx0:fx1] = img[fy0 - oy : fy1 - oy, fx0 - ox : fx1 - ox]
    return frame, (bx + ox, by + oy)


@dataclass(frozen=True, slots=True)
class RangeSample:
    """One labelled hand of the scenes at one distance, as the range protocol makes it."""

    scene: ds.SceneBox
    distance_m: float
    scale: float
    jpeg: bytes  # the camera's frame (1280×720 by default), JPEG q70
    centre: tuple[float, float]  # where the box centre lies in the frame

    @property
    def box_px(self) -> tuple[float, float, float, float]:
        """The labelled box, scaled into the frame (an oracle localisation)."""
        w, h = self.scene.box[2] * self.scale, self.scene.box[3] * self.scale
        return (self.centre[0] - w / 2, self.centre[1] - h / 2, w, h)


def range_samples(boxes: Iterable[ds.SceneBox], distances: Sequence[float],
                  skipped: dict[float, int] | None = None, camera: Camera = TELLO) -> Iterator[RangeSample]:
    """The range protocol's frames: every box at every distance, in order; a distance that would need more than
    MAX_UPSCALE is left out and counted in `skipped` (keyed like `distances`)."""
    cached: tuple[Path, np.ndarray] | None = None
    for sb in boxes:
        if cached is None or cached[0] != sb.image:
            img = cv2.imread(str(sb.image))
            if img is None:
                raise DataError(f"{sb.image} is not a readable image")
            cached = (sb.image, img)  # rows of one image are consecutive; keep one decoded image
        for d in distances:
            s = range_scale(sb.box[3], sb.hagrid_class, d, camera)
            if s > MAX_UPSCALE:
                if skipped is not None:
                    skipped[d] = skipped.get(d, 0) + 1
                continue
            frame, centre = range_frame(cached[1], sb.box, s, camera)
            params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY, *restart_every_row(camera.width, camera.height)]
            ok, buf = cv2.imencode(".jpg", frame, params)
            if not ok:
                raise RuntimeError("JPEG encoding failed")
            yield RangeSample(sb, d, s, buf.tobytes(), centre)


class ReadHand(Protocol):
    """What the range scoring reads of a hand: its box and the gesture read (a HandResult, or a method's)."""

    @property
    def box_px(self) -> tuple[float, float, float, float]: ...
    @property
    def gesture(self) -> str: ...
    @property
    def score(self) -> float: ...


H = TypeVar("H", bound=ReadHand)


def nearest(hands: Sequence[H], centre: tuple[float, float], box_h: float) -> H | None:
    """The hand whose box centre is nearest the labelled box centre, or None; a hand farther than one box height
    away is another hand."""
    best = None
    best_d = math.inf
    for h in hands:
        x, y, w, hh = h.box_px
        d = math.hypot(x + w / 2 - centre[0], y + hh / 2 - centre[1])
        if d < best_d:
            best, best_d = h, d
    return best if best is not None and best_d <= max(box_h, 8.0) else None


def nearest_hand(hands: Sequence[ReadHand], centre: tuple[float, float], box_h: float) -> tuple[str, float]:
    """Gesture and score of the hand `nearest` picks; "none" when there is none."""
    hand = nearest(hands, centre, box_h)
    return (NO_HAND, 0.0) if hand is None else (hand.gesture, hand.score)


def eval_range(params: RangeEval) -> dict:
    from tqdm import tqdm

    boxes = ds.read_scenes(params.scenes)
    distances = params.distances
    pipeline = open_pipeline(params.model, params.task, num_hands=params.num_hands, pipeline=params.pipeline,
                             appearance_model=params.appearance_model, search_width=params.search_width)
    per_d: dict[float, dict[str, list]] = {d: {"t": [], "p": [], "s": []} for d in distances}
    false_actions: dict[str, dict[str, dict[str, int]]] = {}  # distance -> HaGRID class -> read as -> count
    skipped = {d: 0 for d in distances}
    scenes = tqdm(boxes, desc="scenes", unit="box", file=sys.stderr, disable=params.quiet)
    with pipeline:
        for smp in range_samples(scenes, distances, skipped, params.camera):
            # A still stream of `frames` copies (a hovering drone watching a held gesture): the tracking
            # pipelines search over several frames; the last frame is scored. frames=1 is one frame alone.
            pipeline.reset()
            for _ in range(params.frames):
                r = pipeline.process_jpeg(smp.jpeg)
            g, sc = nearest_hand(r.hands, smp.centre, smp.box_px[3])
            if is_false_action(smp.scene.label, g):
                read_as = false_actions.setdefault(_dist_key(smp.distance_m), {}).setdefault(smp.scene.hagrid_class, {})
                read_as[g] = read_as.get(g, 0) + 1
            per_d[smp.distance_m]["t"].append(smp.scene.label)
            per_d[smp.distance_m]["p"].append(g)
            per_d[smp.distance_m]["s"].append(sc)
    t_all = [t for d in distances for t in per_d[d]["t"]]
    p_all = [p for d in distances for p in per_d[d]["p"]]
    s_all = [s for d in distances for s in per_d[d]["s"]]
    if not t_all:
        raise DataError("every distance needs more than 3× upscaling: nothing scored")
    report = score(t_all, p_all, s_all)
    report["false_actions_by_class"] = false_actions
    report["per_distance"] = {}
    for d in distances:
        v = per_d[d]
        rep = score(v["t"], v["p"], v["s"]) if v["t"] else None
        report["per_distance"][_dist_key(d)] = {
            "n": len(v["t"]),
            "skipped_upscale": skipped[d],
            "hand_px": round(params.camera.focal_px * HAND_HEIGHT_M / d, 1),
            "fist_px": round(params.camera.focal_px * FIST_HEIGHT_M / d, 1),
            "accuracy": rep["overall"]["accuracy"] if rep else None,
            "false_action_rate": rep["overall"]["false_action_rate"] if rep else None,
            "no_hand": rep["overall"]["no_hand"] if rep else 0,
            "commands_read_right": rep["overall"]["commands_read_right"] if rep else None,
            "thresholds": rep["thresholds"] if rep else [],
        }
    models = [model_info(pipeline.classifier)]
    if pipeline.appearance is not None:
        models.append({"path": str(pipeline.appearance.model_path), "model_hash": pipeline.appearance.model_hash})
    report.update({"command": "range", "input": str(params.scenes), "models": models,
                   "protocol": {"frame": [params.camera.width, params.camera.height],
                                "hfov_deg": params.camera.hfov_deg, "focal_px": round(params.camera.focal_px, 3),
                                "fist_height_m": FIST_HEIGHT_M, "hand_height_m": HAND_HEIGHT_M,
                                "max_upscale": MAX_UPSCALE, "jpeg_quality": JPEG_QUALITY,
                                "num_hands": params.num_hands, "pipeline": params.pipeline,
                                "search_width": pipeline.spec.search_width,
                                "frames_per_scene": params.frames}})
    return report


def _dist_key(d: float) -> str:
    return f"{d:g}"


def range_extra(report: dict) -> dict[str, object]:
    return {f"acc@{k}": v["accuracy"] for k, v in report["per_distance"].items()}


def format_range(report: dict) -> str:
    lines = ["distance  hand_px  n     accuracy  false_action  no_hand  commands_right  skipped(>3x)"]
    for k, v in report["per_distance"].items():
        lines.append(f"{k + ' m':>8}  {v['hand_px']:>7}  {v['n']:<5} {format_value(v['accuracy']):>8}  "
                     f"{format_value(v['false_action_rate']):>12}  {v['no_hand']:>7}  "
                     f"{format_value(v['commands_read_right']):>14}  {v['skipped_upscale']:>12}")
    return "\n".join(lines)


# -- command line -----------------------------------------------------------------------------------------------


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number of at least 1: {text!r}")
    return value


def distances_arg(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"distances must be numbers separated by commas: {text!r}") from exc
    if not vals or any(v <= 0 or not math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"distances must be positive metres: {text!r}")
    return vals


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="skyhand eval", description="Measure gesture recognition on real data.")
    sub = parser.add_subparsers(dest="what", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", type=Path, default=None, help="write the full report here (and a .png beside it)")
    common.add_argument("--model", type=Path, default=None, help="gesture ONNX (default: models/ of the project)")
    common.add_argument("--quiet", action="store_true", help="no progress bar")
    common.add_argument("--card", type=Path, default=None,
                        help="record the figures in this model card (gesture_model_card.json) under "
                        "evaluation.results; refused unless the card describes the model scored (or --cv folds)")
    lm = sub.add_parser("landmarks", parents=[common], help="a landmarks_kz42 CSV",
                        description="Score the classifier on a landmarks_kz42 CSV (recorders it never saw).")
    lm.add_argument("csv", type=Path)
    lm.add_argument("--exclude-inconsistent", action="store_true",
                    help="leave out rows whose geometry contradicts their label (dataset.geometry_consistent)")
    lm.add_argument("--cv", type=Path, default=None,
                    help="fold models from `skyhand train` (build/cv_models): each row scored by the model that "
                    "never saw its group")
    ph = sub.add_parser("photos", parents=[common], help="DIR/<class>/*.jpg hand crops, HaGRID class names",
                        description="Score the whole pipeline on hand photos: DIR/<class>/*.jpg, HaGRID class names.")
    ph.add_argument("dir", type=Path)
    ph.add_argument("--limit-per-class", type=int, default=_default(PhotosEval, "limit_per_class"), metavar="N",
                    help="score at most N photos of each class, drawn at random (default 0: all)")
    ph.add_argument("--seed", type=int, default=_default(PhotosEval, "seed"), metavar="S",
                    help="seed of that draw (default 0)")
    ph.add_argument("--task", type=Path, default=None, help="hand_landmarker.task (default: models/)")
    ph.add_argument("--frames", type=_positive_int, default=_default(PhotosEval, "frames"), metavar="N",
                    help="show each photo as a still stream of N frames and score the last (default 3: the "
                    "pipeline reads a near hand as taken, mirrored, as taken, and pools the two views)")
    ph.add_argument("--include-training", action="store_true",
                    help="also score photos the model was trained on (listed in models/gesture_train_photos.txt)")
    ph.add_argument("--no-shape-rule", action="store_true",
                    help="without the shape rule (services/vision_worker/shape_rules.py): the pipeline before it")
    rg = sub.add_parser("range", parents=[common], help="DIR/boxes.csv + DIR/images/ (scenes layout)",
                        description="Score the pipeline against distance: the scenes (DIR/boxes.csv + DIR/images/) "
                                    "rescaled as a camera would see them.")
    rg.add_argument("dir", type=Path)
    rg.add_argument("--distances", type=distances_arg, default=list(DEFAULT_DISTANCES), metavar="D1,D2,...")
    rg.add_argument("--task", type=Path, default=None, help="hand_landmarker.task (default: models/)")
    rg.add_argument("--num-hands", type=int, default=_default(RangeEval, "num_hands"),
                    help="hands the landmarker looks for (default 2)")
    rg.add_argument("--pipeline", choices=list(PIPELINES), default=_default(RangeEval, "pipeline"),
                    help="recognition pipeline (default whole-frame: one frame, one pass, as the protocol reads)")
    rg.add_argument("--frames", type=_positive_int, default=_default(RangeEval, "frames"), metavar="N",
                    help="show each scaled scene as a still stream of N frames and score the last (default 1); "
                    "30 = one decision slot at 30 fps, what a hovering drone sees")
    rg.add_argument("--appearance-model", type=Path, default=None, metavar="ONNX",
                    help="appearance classifier for the pipelines that use one (default: models/)")
    rg.add_argument("--camera", type=camera_arg, default=TELLO, metavar="WIDTHxHEIGHT[@HFOV]",
                    help="render each scene for this camera: pixels and horizontal field of view in degrees "
                    f"(default {TELLO.name}, the Tello's; the field of view defaults to {HFOV_DEG:g})")
    # Listed here for --help only: `skyhand eval open-set` runs offline/openset.py, which has its own options and
    # imports this module's scoring rules (services/cli.py sends it there).
    about = ("leave-one-shape-out: non-command shapes no training row shows (trains models; see skyhand eval "
             "open-set --help)")
    sub.add_parser("open-set", help=about, description=about[0].upper() + about[1:] + ".")
    return parser


def record_in_card(card_path: Path, params: EvalParams, report: dict) -> None:
    """Write the overall figures (and, for range, per distance) into card["evaluation"]["results"][key]."""
    card = json.loads(Path(card_path).read_text(encoding="utf-8"))
    cv = isinstance(params, LandmarksEval) and params.cv is not None
    if not cv and report["models"][0]["model_hash"] != card.get("model_hash"):
        raise ValueError(f"{card_path} describes model {card.get('model_hash')}, not the scored "
                         f"{report['models'][0]['model_hash']}")
    key = f"{params.command}:{params.source.name}" + (":cv" if cv else "")
    if isinstance(params, LandmarksEval) and params.exclude_inconsistent:
        key += ":consistent"
    if isinstance(params, RangeEval) and params.camera != TELLO:
        key += f":{params.camera.name}"
    entry: dict = {"overall": report["overall"], "models": [m["model_hash"] for m in report["models"]],
                   "summary": report["summary"]}
    if "per_distance" in report:
        entry["per_distance"] = report["per_distance"]
    if "per_hagrid_class" in report:
        entry["per_hagrid_class_accuracy"] = {c: v["accuracy"] for c, v in report["per_hagrid_class"].items()}
    ev = card.setdefault("evaluation", {})
    if not isinstance(ev, dict):
        ev = card["evaluation"] = {"how": str(ev)}
    ev.setdefault("results", {})[key] = entry
    Path(card_path).write_text(json.dumps(card, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.what == "open-set":
        print("error: the open-set protocol is `skyhand eval open-set` (python -m offline.openset)", file=sys.stderr)
        return 2
    extra: dict[str, object] = {}
    try:
        params = eval_params(args)
        if isinstance(params, LandmarksEval):
            report = eval_landmarks(params)
            table = format_table(report)
        elif isinstance(params, PhotosEval):
            report = eval_photos(params)
            table = format_table(report)
        else:
            report = eval_range(params)
            extra = range_extra(report)
            table = format_table(report) + "\n" + format_range(report)
    except (DataError, ModelError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    line = summary_line(report, extra)
    report["summary"] = line
    write_outputs(report, args.json, f"{params.command}: {params.source}")
    if args.card is not None:
        try:
            record_in_card(args.card, params, report)
        except (OSError, ValueError, KeyError) as exc:
            print(f"error: --card: {exc}", file=sys.stderr)
            return 2
    print(table)
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
