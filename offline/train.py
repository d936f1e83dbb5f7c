"""Train the gesture classifier (`skyhand train`): a small shape MLP on landmarks of real people, plus direction rules.

Data (see dataset.py for the honesty rules):
- `landmarks/landmarks_kz42.csv` (17 recorder groups) and
- MediaPipe landmarks of the *train* part of `photos/` (about 12,000 HaGRID crops of thousands of people, padded and
  run through MediaPipe exactly as `skyhand eval photos` does; cached under build/landmark_cache/); with
  `--small-photos` also the same photos shrunk to far-hand sizes (46, 35, 28 px tall, JPEG q70:
  dataset.small_hand_view), whose noisier landmarks are what the classifier sees at 3-5 m.
`photos_wide/`, `scenes/` and the held-out part of `photos/` never train the model.

Model (features.py explains why): the ONNX graph takes kz42+z rows [N, 64] (kz42, the landmarks' depth, a has-depth
flag; GestureClassifier pads 42-wide kz42 rows with "no depth") and outputs softmax "probs" [N, 9 (+ user classes)]
over the project labels. Inside, a 74-128-64-6 MLP classifies the hand *shape* from handedness-, rotation- and
size-free features plus depth, its logits divided by a temperature fitted on person-disjoint out-of-fold
predictions (so a score of 0.6 means about 60 % right), and fixed direction rules turn shapes into commands.
Training also uses synthetic `four` rows (synthetic_four) and leaves out CSV rows whose geometry contradicts their
label (dataset.geometry_consistent; --keep-inconsistent keeps them).

User samples (`--extra CSV`, repeatable; the landmarks_kz42 layout that `skyhand record` writes): the rows are added
to the base data, mirrored_frame respected (0 = an ordinary camera: x is flipped into the mirrored convention). A
`target` that is a project label adds samples to it (`pointing_any` = any pointing direction, `unknown` is skipped);
any other name ([a-z][a-z0-9_]*) becomes a new class: it is a shape of its own with no direction rule, and the labels
list grows: gesture_labels.json = the 9 project labels, then the new names in order of first appearance (so existing
label indices never move). Their `group` column (prefixed "extra:") is one person for the validation folds. A new
class makes the drone do nothing until it is mapped to a command in the commander's gesture map
(services/commander/gesture_map.yaml or `--map`).

Validation: group K-fold. The CSV's groups are dealt into K folds (person-disjoint); the train photos into K folds
by hash. Fold k's model trains without CSV fold k and photo fold k and scores both. The fold models are written to
--cv-out (default build/cv_models/) so `python -m offline.evaluate landmarks CSV --cv build/cv_models`
scores every CSV row with a model that never saw its recorder. The shipped model trains on everything allowed.

Outputs (in --out, default models/): gesture_classifier.onnx, gesture_labels.json, gesture_model_card.json and
gesture_train_photos.txt (12-hex sha256 prefixes of the photos it trained on, so `eval photos` can refuse to score
them).

torch is imported inside the functions that train or export (here and in gesture_onnx.py), never at import: services
run the exported ONNX with onnxruntime.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict

from offline import dataset as ds
from offline import shape_model as S
from offline.gesture_onnx import write_model
from services.vision_worker import features as F
from services.vision_worker.classifier import LABELS_FILE, MODEL_FILE
from shared.config import REPO_ROOT
from shared.vocabulary import GESTURES, OTHER, gesture_of_hagrid

if TYPE_CHECKING:  # for annotations only: torch is imported at run time inside the trainer
    import torch

CARD_FILE = "gesture_model_card.json"

# CSV target → shape. Every pointing target (any direction, pointing_any too) is the pointing shape: the direction
# comes from the rules, so rows whose direction the source does not give are now usable.
CSV_SHAPE = {
    "open_palm": "palm",
    "fist": "fist",
    "thumbs_up": "thumb",
    "thumbs_down": "thumb",
    "pointing_up": "point",
    "point_left_user": "point",
    "point_right_user": "point",
    "pointing_any": "point",
    "victory": "victory",
    OTHER: "other",
}
# g19 (arav1516) "Left"/"Right" are a thumbs-up turned sideways (its README): the thumb *shape*, which the thumb
# rule turns into `other`. Taught as `other`, they would contradict every tilted thumbs-up of the other recorders.
SIDEWAYS_THUMB_ROWS = {("g19", "Left"), ("g19", "Right")}
# HaGRID class → shape; everything else is `other`. HaGRID's *_inverted classes are the back of the hand turned to
# the camera (fingers still up), not upside down: no command, so the shape model has to learn them as `other`.
HAGRID_SHAPE = {
    "palm": "palm",
    "stop": "palm",
    "fist": "fist",
    "like": "thumb",
    "dislike": "thumb",
    "one": "point",
    "peace": "victory",
}


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 1234
    epochs: int = 25
    batch_size: int = 512
    lr: float = 3e-3
    weight_decay: float = 1e-4
    hidden: tuple[int, ...] = (128, 64)
    dropout: float = 0.1
    folds: int = 5
    # 3 copies at +-25 % per-axis scale (hands turned away from the camera): chosen on the person-disjoint folds
    # (2 copies at 15 % before; 35 % was worse).
    aug_copies: int = 3
    scale_jitter: float = 0.25
    noise_std: float = 0.012
    # Inverse-frequency class weights raised to this power: partial balancing.
    class_weight_power: float = 0.5
    # Share of augmented copies of rows with depth whose depth is dropped (flag 0).
    z_drop: float = 0.5
    # Synthetic "four" (thumb folded into the palm, `other`) made from this share of the open palms trained on.
    synth_four: float = 0.5
    # Members per model: each an MLP from its own seed, their shape logits averaged (in the ONNX graph too).
    ensemble: int = 1
    # Small-hand copies of the train photos (dataset.small_hand_view), one per height; `--small-photos` trains with
    # SMALL_PHOTO_HEIGHTS. Off by default: measured, they did not beat the model without them at equal false actions
    # on the range protocol (docs/numbers.md, "Recognition").
    small_photo_heights: tuple[int, ...] = ()
    # Out-of-plane turns of the hands that have depth: each augmented copy of such a row is turned about the image's
    # vertical and horizontal axes by up to this many degrees each (uniform), then seen from the front again.
    view_tilt_deg: float = 0.0


# A 0.19 m hand at 3, 4 and 5 m on the range camera.
SMALL_PHOTO_HEIGHTS: tuple[int, ...] = (46, 35, 28)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class TrainSet:
    feat: np.ndarray  # (n, F.N_INPUT) kz42+z (CSV rows: no depth, flag 0)
    shape: np.ndarray  # (n,) int index into the shapes (S.SHAPES, then the user classes)
    label: np.ndarray  # (n,) str: the label it is scored as (pointing_any kept)
    source: np.ndarray  # (n,) "csv" | "extra" | "photo" | "photo_small" | "synthetic"
    group: np.ndarray  # (n,) CSV group, or "photo"
    fold: np.ndarray  # (n,) int
    photo_hash: np.ndarray  # (n,) str ("" for CSV rows)
    # (n,) bool: the label can only be told from depth (HaGRID *_inverted: the back of the hand, shaped like the
    # palm in 2-D), so augmentation never drops this row's depth.
    needs_depth: np.ndarray


def new_labels(targets: np.ndarray) -> list[str]:
    """User classes among CSV targets (not project labels, not pointing_any), in order of first appearance."""
    known = set(GESTURES) | {ds.POINTING_ANY}
    return list(dict.fromkeys(t for t in targets.tolist() if t not in known))


def deal_folds(groups: np.ndarray, folds: int) -> dict[str, int]:
    """Deal groups into folds, largest first, each to the fold with the fewest rows so far: balanced, deterministic."""
    sizes = {g: int((groups == g).sum()) for g in sorted(set(groups.tolist()))}
    load = [0] * folds
    fold_of: dict[str, int] = {}
    for g in sorted(sizes, key=lambda k: (-sizes[k], k)):
        k = int(np.argmin(load))
        fold_of[g] = k
        load[k] += sizes[g]
    return fold_of


def csv_part(rows: ds.LandmarkRows, folds: int, shapes: tuple[str, ...] = S.SHAPES, source: np.ndarray | None = None,
             fold_of: dict[str, int] | None = None) -> TrainSet:
    """CSV rows (base and --extra) → a TrainSet; a target that is not a project label is its own (user) shape."""
    sidx = {s: i for i, s in enumerate(shapes)}
    shape = []
    for t, g, raw in zip(rows.target, rows.group, rows.label_raw, strict=True):
        if (g, raw) in SIDEWAYS_THUMB_ROWS:
            shape.append(sidx["thumb"])
        else:
            shape.append(sidx[CSV_SHAPE.get(t, t)])
    if fold_of is None:
        fold_of = deal_folds(rows.group, folds)
    n = len(rows.target)
    return TrainSet(
        feat=F.pad_to_input(rows.x),
        shape=np.array(shape, dtype=np.int64),
        label=rows.target,
        source=np.full(n, "csv") if source is None else source,
        group=rows.group,
        fold=np.array([fold_of[g] for g in rows.group], dtype=np.int64),
        photo_hash=np.full(n, ""),
        needs_depth=np.zeros(n, dtype=bool),
    )


def photo_part(extracted: dict[str, np.ndarray], folds: int, shapes: tuple[str, ...] = S.SHAPES,
               source: str = "photo") -> TrainSet:
    keep = (extracted["split"] == "train") & extracted["found"]
    pts = extracted["points"][keep]
    cls = extracted["cls"][keep]
    hashes = extracted["hash"][keep]
    sidx = {s: i for i, s in enumerate(shapes)}
    # Photos are ordinary (unmirrored) camera pictures, like the drone's: the same x flip as the pipeline, and
    # MediaPipe's depth, as the pipeline gives it.
    feat = F.hand_batch(list(pts), mirrored=False)
    n = len(cls)
    return TrainSet(
        feat=feat,
        shape=np.array([sidx[HAGRID_SHAPE.get(c, "other")] for c in cls], dtype=np.int64),
        label=np.array([gesture_of_hagrid(c) for c in cls]),
        source=np.full(n, source),
        group=np.full(n, "photo"),
        # By hash: a photo's small copies fall in its own fold.
        fold=np.array([int(h[8:16], 16) % folds for h in hashes], dtype=np.int64),
        photo_hash=hashes,
        needs_depth=np.array([c.endswith("_inverted") for c in cls], dtype=bool),
    )


def concat(a: TrainSet, b: TrainSet) -> TrainSet:
    return TrainSet(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in TrainSet.__dataclass_fields__))


def augment(feat: np.ndarray, cfg: TrainConfig, rng: np.random.Generator,
            keep_depth: np.ndarray | None = None) -> np.ndarray:
    """Copies with per-axis scale jitter (a hand turned a little away from the camera looks narrower or shorter)
    and landmark noise (MediaPipe's estimates wobble); rotation and mirroring are not needed, the shape features
    ignore them. Depth gets its own scale jitter and noise, and is dropped (flag 0) from a share cfg.z_drop of the
    rows that have it, so the no-depth path (CSV rows, synthetic hands) learns from the photos too, except rows
    marked keep_depth: a back of the hand without depth is a palm, and taught as `other` it would teach the no-depth
    path that palms are sometimes no command."""
    f = F.pad_to_input(feat).astype(np.float64)
    n = len(f)
    if cfg.view_tilt_deg > 0.0:
        f = turn_out_of_plane(f, cfg.view_tilt_deg, rng)
    pts = f[:, : F.N_FEATURES].reshape(-1, 21, 2)
    sc = 1 + rng.uniform(-cfg.scale_jitter, cfg.scale_jitter, (n, 1, 2))
    pts = pts * sc + rng.normal(0, cfg.noise_std, pts.shape)
    pts = pts - pts[:, :1, :]
    flag = f[:, -1:].copy()
    z = f[:, F.N_FEATURES : F.N_FEATURES + F.N_Z]
    z = z * (1 + rng.uniform(-cfg.scale_jitter, cfg.scale_jitter, (n, 1))) + rng.normal(0, cfg.noise_std, z.shape)
    z = z - z[:, :1]
    drop = rng.random((n, 1)) < cfg.z_drop
    if keep_depth is not None:
        drop &= ~np.asarray(keep_depth, dtype=bool)[:, None]
    flag[drop] = 0.0
    peak = np.abs(pts.reshape(n, -1)).max(axis=1, keepdims=True)
    peak[peak == 0.0] = 1.0
    out = np.concatenate([pts.reshape(n, -1) / peak, z / peak * flag, flag], axis=1)
    return out.astype(np.float32)


def turn_out_of_plane(feat: np.ndarray, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    """kz42+z rows with depth turned about the wrist by a random yaw and pitch (each within max_deg) and seen
    from the front again (orthographic: the turned x, y; the turned z as depth); rows without depth unchanged."""
    f = np.array(feat, dtype=np.float64, copy=True)
    has = f[:, -1] > 0.5
    if not has.any():
        return f
    n = int(has.sum())
    xy = f[has, : F.N_FEATURES].reshape(n, 21, 2)
    z = f[has, F.N_FEATURES : F.N_FEATURES + F.N_Z]
    x, y = xy[..., 0], xy[..., 1]
    yaw, pitch = (np.radians(rng.uniform(-max_deg, max_deg, (n, 1))) for _ in range(2))
    x, z = x * np.cos(yaw) + z * np.sin(yaw), -x * np.sin(yaw) + z * np.cos(yaw)
    y, z = y * np.cos(pitch) - z * np.sin(pitch), y * np.sin(pitch) + z * np.cos(pitch)
    peak = np.maximum(np.abs(x).max(axis=1, keepdims=True), np.abs(y).max(axis=1, keepdims=True))
    peak[peak == 0.0] = 1.0
    f[has, : F.N_FEATURES] = (np.stack([x, y], axis=-1) / peak[:, :, None]).reshape(n, -1)
    f[has, F.N_FEATURES : F.N_FEATURES + F.N_Z] = z / peak
    return f


def synthetic_four(data: TrainSet, rng: np.random.Generator, share: float) -> TrainSet:
    """`four` (thumb folded across the palm: no command) made from open palms of every recorder and photo.

    Why: only one recorder (g12) shows `four`, so with that recorder held out nothing teaches the model that a palm
    whose thumb tip lies *inside* the palm is not open_palm, and g12's fours are read as open palms (and other
    recorders' palms drift towards `other`). In the palm frame (knuckle 5 -> 17 axis, t; its normal towards the
    fingers, u, in palm widths), g12's fours have the thumb tip at t 0.29..0.81 (10-90 %), every recorder's open
    palms at t < -0.3 (90 %). A synthetic four moves the thumb tip (4) to t ~ U(0.2, 0.85), u ~ U(-0.15, 0.45)
    and the thumb's IP joint (3) to between its MCP (2) and the new tip; depth, where known, puts the tip just in
    front of the palm. Each synthetic row keeps its source's group and fold (person-disjoint validation holds)."""
    palm = np.nonzero(data.shape == S.SHAPES.index("palm"))[0]
    take = palm[rng.random(len(palm)) < share]
    if len(take) == 0:
        return TrainSet(*(getattr(data, f)[:0] for f in TrainSet.__dataclass_fields__))
    f = data.feat[take].astype(np.float64).copy()
    p = f[:, : F.N_FEATURES].reshape(-1, 21, 2)
    a, v = p[:, 5], p[:, 17] - p[:, 5]
    width = np.linalg.norm(v, axis=1, keepdims=True) + S.EPS
    nrm = np.stack([-v[:, 1], v[:, 0]], axis=1) / width
    nrm *= np.sign((nrm * (p[:, 9] - p[:, 0])).sum(axis=1, keepdims=True) + S.EPS)
    n = len(take)
    tip = a + rng.uniform(0.2, 0.85, (n, 1)) * v + rng.uniform(-0.15, 0.45, (n, 1)) * nrm * width
    p[:, 4] = tip
    p[:, 3] = p[:, 2] + rng.uniform(0.45, 0.65, (n, 1)) * (tip - p[:, 2])
    z = f[:, F.N_FEATURES : F.N_FEATURES + F.N_Z]
    z[:, 4] = z[:, [5, 9, 13, 17]].mean(axis=1) - 0.05
    z[:, 3] = (z[:, 2] + z[:, 4]) / 2
    rel = p.reshape(n, -1)
    peak = np.abs(rel).max(axis=1, keepdims=True)
    flag = f[:, -1:]
    feat = np.concatenate([rel / peak, z / peak * flag, flag], axis=1).astype(np.float32)
    return TrainSet(
        feat=feat,
        shape=np.full(n, S.SHAPES.index("other"), dtype=np.int64),
        label=np.full(n, OTHER),
        source=np.full(n, "synthetic"),
        group=data.group[take],
        fold=data.fold[take],
        photo_hash=np.full(n, ""),
        needs_depth=data.needs_depth[take],
    )


def class_weights(y: np.ndarray, power: float, n_shapes: int = len(S.SHAPES)) -> np.ndarray:
    counts = np.bincount(y, minlength=n_shapes).astype(np.float64)
    w = np.zeros(n_shapes)
    present = counts > 0
    w[present] = (counts[present].sum() / (present.sum() * counts[present])) ** power
    w *= counts.sum() / float((w * counts).sum())
    return w.astype(np.float32)


class _Trainer:
    """Holds the torch pieces; created only inside `main`, so importing this module does not import torch."""

    def __init__(self, cfg: TrainConfig, n_shapes: int = len(S.SHAPES)) -> None:
        import torch

        self.torch = torch
        self.cfg = cfg
        self.n_shapes = n_shapes
        # One thread: a 74-input MLP on 512-row batches gains little from more, and on a busy machine a second
        # OpenMP thread waiting for a core slows every step down several times.
        torch.set_num_threads(1)
        torch.use_deterministic_algorithms(True)

    def build(self) -> torch.nn.Module:
        nn = self.torch.nn
        layers: list[torch.nn.Module] = []
        width = S.N_SHAPE_FEATURES_Z
        for h in self.cfg.hidden:
            layers += [nn.Linear(width, h), nn.ReLU(), nn.Dropout(self.cfg.dropout)]
            width = h
        layers.append(nn.Linear(width, self.n_shapes))
        return nn.Sequential(*layers)

    def fit(self, feat: np.ndarray, y: np.ndarray, seed: int, progress: object | None = None,
            keep_depth: np.ndarray | None = None) -> list[torch.nn.Module]:
        """cfg.ensemble members, member m trained from seed + 1000 m (its own augmentation, init and order)."""
        return [self.fit_one(feat, y, seed + 1000 * m, progress if m == self.cfg.ensemble - 1 else None, keep_depth)
                for m in range(self.cfg.ensemble)]

    def fit_one(self, feat: np.ndarray, y: np.ndarray, seed: int, progress: object | None = None,
                keep_depth: np.ndarray | None = None) -> torch.nn.Module:
        torch = self.torch
        cfg = self.cfg
        rng = np.random.default_rng(seed)
        xs = [S.shape_features(feat)] + [S.shape_features(augment(feat, cfg, rng, keep_depth))
                                         for _ in range(cfg.aug_copies)]
        x = np.concatenate(xs)
        yy = np.tile(y, cfg.aug_copies + 1)
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        model = self.build()
        xt = torch.from_numpy(x)
        yt = torch.from_numpy(yy)
        weights = class_weights(yy, cfg.class_weight_power, self.n_shapes)
        loss_fn = torch.nn.CrossEntropyLoss(weight=torch.from_numpy(weights))
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        steps = max(1, math.ceil(len(x) / cfg.batch_size))
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps, pct_start=0.15)
        model.train()
        for _ in range(cfg.epochs):
            order = torch.randperm(len(x), generator=gen)
            for i in range(steps):
                idx = order[i * cfg.batch_size : (i + 1) * cfg.batch_size]
                loss = loss_fn(model(xt[idx]), yt[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
            if progress is not None:
                progress.update(1)  # type: ignore[attr-defined]
        model.eval()
        return model

    def logits(self, model: torch.nn.Module | Sequence[torch.nn.Module], feat: np.ndarray) -> np.ndarray:
        """Shape logits of one MLP, or averaged over an ensemble's members (a list, as fit returns)."""
        members = [model] if isinstance(model, self.torch.nn.Module) else list(model)
        with self.torch.no_grad():
            x = self.torch.from_numpy(S.shape_features(F.pad_to_input(feat)))
            return np.mean([m(x).numpy().astype(np.float64) for m in members], axis=0)


def fit_temperature(logits: np.ndarray, y: np.ndarray) -> float:
    """The T minimising the negative log-likelihood of softmax(logits / T) (a 1-D search is enough)."""

    def nll(t: float) -> float:
        z = logits / t
        z = z - z.max(axis=1, keepdims=True)
        logp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
        return float(-logp[np.arange(len(y)), y].mean())

    grid = np.exp(np.linspace(np.log(0.3), np.log(5.0), 200))
    return float(grid[int(np.argmin([nll(t) for t in grid]))])


def label_probs(logits: np.ndarray, feat: np.ndarray, temperature: float) -> np.ndarray:
    z = logits / temperature
    z = z - z.max(axis=1, keepdims=True)
    p = np.exp(z)
    return S.combine_shapes(p / p.sum(axis=1, keepdims=True), feat)


OPERATING_POINT = {
    "confidence_floor": 0.6,
    "where": "services/commander/main.py (confidence_floor): a prediction scoring under it is no action; figures "
    "named *_conf0.6 are after that floor, the others raw (every prediction taken)",
    "choice": "kept at 0.6 (chosen on the out-of-fold validation predictions, validation.*.floors, never on test "
    "data): a higher floor trades correct commands for fewer false actions (see validation.*.floors); no floor up "
    "to 0.95 brings the CSV's out-of-fold false-action rate to 0.5 %. No extra rejection is built into the model: "
    "per-class score thresholds and a bias towards `other`, each chosen on 4 folds and applied to the 5th, moved "
    "along the same accuracy / false-action curve as the floor does and were not better than it. The commander's "
    "voting over frames (min_share, min_votes) cuts per-frame false actions further",
}


KNOWN_LIMITS = [
    "Person-disjoint CSV validation is far below the 98 % target: shapes that only one recorder shows are unseen "
    "when that recorder is held out (g08 pinch is read as fist; g12 four is helped by the synthetic fours, not "
    "solved); g01 (a quarter of the rows) has palms and fists at every angle that the model reads as `other`; "
    "pointers aimed at the floor or the camera (pointing_any) are `other` by the direction rule.",
    "CSV rows have no depth: on them the model cannot tell the back of the hand from the palm; in the pipeline "
    "MediaPipe's depth is used (HaGRID stop_inverted is then `other`). peace_inverted (back-of-hand victory) is still "
    "read as victory: no training photo shows it.",
    "Photos where MediaPipe finds no hand count as wrong for a command: about 4.5 % of held-out photos.",
    "Range: past about 2 m MediaPipe's whole-frame detector finds almost no hand (a detection limit, not the "
    "classifier's).",
    "Handedness is not used (see method.handedness).",
    "Tried and not kept (person-disjoint folds): an ensemble of 3 MLPs (training.config.ensemble) gave no gain at 3x "
    "the training time; a synthetic pinch (thumb on the index tip in front of a fist) did not stop g08's pinches "
    "being read as fists and made the rest worse.",
]


def read_extra(paths: Sequence[Path]) -> ds.LandmarkRows | None:
    """User-recorded rows (--extra, landmarks_kz42 layout): mirrored_frame respected, new target names allowed,
    rows whose geometry contradicts a project label left out. Groups are prefixed "extra:" (an empty group: the
    file name) so they never merge with a base recorder; they are dealt into the validation folds like any other."""
    parts = []
    for path in paths:
        r = ds.read_landmarks_csv(path, allow_new_labels=True, exclude_inconsistent=True)
        groups = np.array([f"extra:{g or Path(path).stem}" for g in r.group.tolist()]).astype(str)
        parts.append(ds.LandmarkRows(r.x, r.target, groups, r.label_raw, r.skipped))
    if not parts:
        return None
    skipped: dict[str, int] = {}
    for r in parts:
        for k, v in r.skipped.items():
            skipped[k] = skipped.get(k, 0) + v
    return ds.LandmarkRows(
        np.concatenate([r.x for r in parts]).reshape(-1, 42),
        np.concatenate([r.target for r in parts]).astype(str),
        np.concatenate([r.group for r in parts]).astype(str),
        np.concatenate([r.label_raw for r in parts]).astype(str),
        skipped,
    )


def floor_table(probs: np.ndarray, truths: Sequence[str], classes: Sequence[str]) -> list[dict]:
    """Accuracy / false-action rate of out-of-fold predictions for candidate confidence floors (validation only)."""
    from offline import evaluate as ev

    pred = [classes[i] for i in probs.argmax(axis=1)]
    score = probs.max(axis=1)
    out = []
    for floor in (0.0, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95):
        g = ev.gate(pred, score, floor)
        out.append({
            "floor": floor,
            "accuracy": round(float(np.mean([ev.is_correct(t, q) for t, q in zip(truths, g, strict=True)])), 4),
            "false_action_rate": round(float(np.mean([ev.is_false_action(t, q)
                                                      for t, q in zip(truths, g, strict=True)])), 4),
        })
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="skyhand train", description="Train the gesture classifier.")
    parser.add_argument("--data", help="shared data folder (default: $SKYHAND_DATA or ../shared/data)")
    parser.add_argument("--out", type=Path, default=None, help="models folder (default: models/ in the project)")
    parser.add_argument("--cv-out", type=Path, default=None, help="fold models (default: build/cv_models/)")
    parser.add_argument("--cache", type=Path, default=None, help="landmark cache (default: build/landmark_cache/)")
    parser.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    parser.add_argument("--seed", type=int, default=TrainConfig.seed)
    parser.add_argument("--ensemble", type=int, default=None, metavar="N",
                        help=f"MLPs per model, their logits averaged (default {TrainConfig.ensemble})")
    parser.add_argument(
        "--extra", type=Path, action="append", default=[], metavar="CSV",
        help="user-recorded rows in the landmarks_kz42 layout, added to the base data (repeatable); a target that is "
        "not a project label becomes a new class, appended to the labels")
    parser.add_argument("--keep-inconsistent", action="store_true",
                        help="also train on CSV rows whose geometry contradicts their label (dataset.py)")
    parser.add_argument("--no-photos", action="store_true", help="train on the landmark CSV only")
    parser.add_argument("--small-photos", action="store_true",
                        help="also train on the train photos shrunk to far-hand sizes "
                        f"({', '.join(map(str, SMALL_PHOTO_HEIGHTS))} px tall; extracted once, then cached)")
    parser.add_argument("--view-tilt", type=float, default=TrainConfig.view_tilt_deg, metavar="DEG",
                        help="turn augmented copies of hands with depth out of the image plane by up to DEG degrees "
                        f"about each axis (default {TrainConfig.view_tilt_deg:g})")
    parser.add_argument("--no-cv", action="store_true", help="skip the validation folds (temperature stays 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


class TrainOptions(BaseModel):
    """`skyhand train`: where the data and the outputs are and what to train on; the defaults are the command
    line's (train_options builds these from its flags)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    data: str | None = None  # the shared data folder; None: $SKYHAND_DATA, else ../shared/data
    out: Path | None = None  # the models folder; None: models/ of the project
    cv_out: Path | None = None  # the fold models; None: build/cv_models/
    cache: Path | None = None  # the photo landmark cache; None: build/landmark_cache/
    epochs: int = TrainConfig.epochs
    seed: int = TrainConfig.seed
    ensemble: int = TrainConfig.ensemble
    extra: tuple[Path, ...] = ()  # user-recorded CSVs in the landmarks_kz42 layout
    keep_inconsistent: bool = False  # also train on CSV rows whose geometry contradicts their label
    photos: bool = True  # the train part of photos/ too, not the landmark CSV alone
    small_photos: bool = False  # and those photos shrunk to far-hand sizes (SMALL_PHOTO_HEIGHTS)
    view_tilt_deg: float = TrainConfig.view_tilt_deg
    cross_validate: bool = True  # the validation folds (without them the temperature stays 1)
    quiet: bool = False

    def config(self) -> TrainConfig:
        return TrainConfig(seed=self.seed, epochs=self.epochs, view_tilt_deg=self.view_tilt_deg,
                           ensemble=self.ensemble,
                           small_photo_heights=SMALL_PHOTO_HEIGHTS if self.small_photos and self.photos else ())


def train_options(args: argparse.Namespace) -> TrainOptions:
    """The options of `skyhand train`'s parsed command line."""
    return TrainOptions(data=args.data, out=args.out, cv_out=args.cv_out, cache=args.cache, epochs=args.epochs,
                        seed=args.seed, ensemble=args.ensemble if args.ensemble is not None else TrainConfig.ensemble,
                        extra=tuple(args.extra), keep_inconsistent=args.keep_inconsistent, photos=not args.no_photos,
                        small_photos=args.small_photos, view_tilt_deg=args.view_tilt, cross_validate=not args.no_cv,
                        quiet=args.quiet)


def main(argv: list[str] | None = None) -> int:
    return train(train_options(build_parser().parse_args(argv)))


@dataclass
class Corpus:
    """What the model trains and is validated on, with what its model card says of where it came from."""

    rows: ds.LandmarkRows  # the base landmark CSV
    consistent: np.ndarray  # (len(rows.target),) bool: the row's geometry agrees with its label
    data: TrainSet  # every row: base CSV, --extra, photos, small photos, then the synthetic ones
    use: np.ndarray  # (len(data.label),) bool: trained on
    classes: tuple[str, ...]  # the model's labels: GESTURES, then the user classes
    shapes: tuple[str, ...]  # the MLP's outputs: SHAPES, then the user classes
    n_real: int = 0  # rows before the synthetic ones
    extra_info: dict | None = None
    photo_info: dict = field(default_factory=lambda: {"used": False})
    train_photo_ids: list[str] | None = None  # 12-hex content-hash prefixes of every photo of the train part

    def add(self, part: TrainSet) -> None:
        self.data = concat(self.data, part)
        self.use = np.concatenate([self.use, np.ones(len(part.label), dtype=bool)])


def train(options: TrainOptions) -> int:
    try:
        import onnxruntime as ort
        import torch
        import tqdm  # noqa: F401  # the progress bars of fit_models
    except ImportError as exc:
        _log(f"error: training needs torch and onnx: .venv/bin/pip install torch==2.13.0 onnx==1.23.2 ({exc})")
        return 2

    data_dir = ds.resolve_data_dir(options.data)
    csv_path = data_dir / ds.CSV_REL
    if not csv_path.is_file():
        _log(f"error: {csv_path} not found; set SKYHAND_DATA to the shared data folder")
        return 2
    out_dir = options.out if options.out is not None else REPO_ROOT / "models"
    cv_dir = options.cv_out if options.cv_out is not None else REPO_ROOT / "build" / "cv_models"
    cache_dir = options.cache if options.cache is not None else REPO_ROOT / "build" / "landmark_cache"
    cfg = options.config()
    t_start = time.perf_counter()

    rows = ds.read_landmarks_csv(csv_path)
    try:
        extra = read_extra(options.extra)
    except ds.DataError as exc:
        _log(f"error: --extra: {exc}")
        return 2
    corpus = assemble(rows, extra, options, cfg, data_dir, cache_dir)
    trainer = _Trainer(cfg, len(corpus.shapes))
    folds = list(range(cfg.folds)) if options.cross_validate else []
    final, fold_models, oof_logits = fit_models(trainer, corpus, folds, options.quiet)
    data = corpus.data
    real = corpus.use & (data.source != "synthetic")
    temperature = fit_temperature(oof_logits[real], data.shape[real]) if folds else 1.0
    _log(f"temperature (fitted on out-of-fold shape logits): {temperature:.3f}")
    validation: dict | None = None
    if folds:
        validation = validate(corpus, oof_logits, temperature, cfg.folds)
        write_fold_models(corpus, fold_models, oof_logits, temperature, cv_dir)
        validation["cv_models"] = "written to build/cv_models/fold*/ (not committed)"

    onnx_path = write_model(out_dir, final, temperature, corpus.classes)
    # The exported graph must agree with the numpy reference, or the figures above would describe another model.
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    probe = data.feat[:: max(1, len(data.feat) // 2000)]
    got = sess.run(["probs"], {"features": probe})[0]
    want = label_probs(trainer.logits(final, probe), probe, temperature)
    if not np.allclose(got, want, atol=1e-4):
        _log(f"error: ONNX output differs from the numpy reference by {np.abs(got - want).max():.2e}")
        return 1
    if corpus.train_photo_ids is not None:
        # Every photo of the train part, hand found or not: the held-out figure must be the held-out part only.
        (out_dir / ds.TRAIN_PHOTOS_FILE).write_text("\n".join(corpus.train_photo_ids) + "\n", encoding="utf-8")

    card = model_card(onnx_path, corpus, cfg, temperature, validation, csv_path,
                      keep_inconsistent=options.keep_inconsistent, framework=f"torch {torch.__version__}",
                      seconds=round(time.perf_counter() - t_start, 1))
    (out_dir / CARD_FILE).write_text(json.dumps(card, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    _log(f"wrote {onnx_path.name} ({card['size_bytes']} bytes, sha256 {card['model_hash']}), {LABELS_FILE}, "
         f"{CARD_FILE}")
    _log(f"done in {time.perf_counter() - t_start:.1f} s")
    return 0


# -- the training data --------------------------------------------------------------------------------------------


def assemble(rows: ds.LandmarkRows, extra: ds.LandmarkRows | None, options: TrainOptions, cfg: TrainConfig,
             data_dir: Path, cache_dir: Path) -> Corpus:
    """The base CSV, the user's rows, the photos and the synthetic fours, dealt into the validation folds."""
    added = new_labels(extra.target) if extra is not None else []
    shapes = (*S.SHAPES, *added)
    all_groups = rows.group if extra is None else np.concatenate([rows.group, extra.group])
    fold_of = deal_folds(all_groups, cfg.folds)
    consistent = ds.geometry_consistent(rows.x, rows.target)
    use = consistent.copy() if not options.keep_inconsistent else np.ones(len(rows.target), dtype=bool)
    corpus = Corpus(rows, consistent, csv_part(rows, cfg.folds, shapes, fold_of=fold_of), use,
                    classes=(*GESTURES, *added), shapes=shapes)
    _log(f"landmark CSV: {len(rows.target)} rows from {len(set(rows.group.tolist()))} groups (skipped {rows.skipped}); "
         f"{int((~consistent).sum())} rows contradict their label's geometry"
         + (" (kept)" if options.keep_inconsistent else " (not trained on)"))
    if extra is not None:
        corpus.add(csv_part(extra, cfg.folds, shapes, source=np.full(len(extra.target), "extra"), fold_of=fold_of))
        corpus.extra_info = {
            "files": [p.name for p in options.extra],
            "rows": len(extra.target),
            "skipped": extra.skipped,
            "groups": sorted(set(extra.group.tolist())),
            "new_labels": added,
            "by_target": {t: int((extra.target == t).sum()) for t in sorted(set(extra.target.tolist()))},
        }
        _log(f"extra: {len(extra.target)} rows from {len(options.extra)} file(s), new labels {added or 'none'}")
    if options.photos:
        add_photos(corpus, data_dir / ds.PHOTOS_REL, cache_dir, cfg, progress=not options.quiet)

    corpus.n_real = len(corpus.data.label)
    data, use = corpus.data, corpus.use
    synth = synthetic_four(TrainSet(*(getattr(data, f)[use] for f in TrainSet.__dataclass_fields__)),
                           np.random.default_rng(cfg.seed), cfg.synth_four)
    corpus.add(synth)
    _log(f"synthetic four (thumb folded into the palm, other): {len(synth.label)} rows")
    return corpus


def add_photos(corpus: Corpus, photos_dir: Path, cache_dir: Path, cfg: TrainConfig, progress: bool) -> None:
    """The landmarks of the train part of photos/ (and of its small copies, cfg.small_photo_heights)."""
    photos = ds.list_photos(photos_dir)
    ext = ds.extract_photo_landmarks(photos, cache_dir / "photos.npz", progress=progress)
    part = photo_part(ext, cfg.folds, corpus.shapes)
    corpus.add(part)
    is_train = ext["split"] == "train"
    corpus.train_photo_ids = sorted({h[:12] for h in ext["hash"][is_train]})
    corpus.photo_info = {
        "used": True,
        "folder": f"$SKYHAND_DATA/{ds.PHOTOS_REL.as_posix()}",
        "split": f"sha256 of the photo bytes: first 8 hex digits as an integer mod 100 < {ds.HELD_OUT_PERCENT} "
        "= held out (never trained on), else train",
        "photos_in_folder": len(photos),
        "train_part": int(is_train.sum()),
        "held_out_part": int((~is_train).sum()),
        "train_with_a_hand_found": len(part.label),
        "preparation": ds.PREP_KEY,
        "depth": "MediaPipe z of every landmark (kz42+z input, flag 1)",
        "train_by_class": {c: int(((ext["cls"] == c) & is_train & ext["found"]).sum())
                           for c in sorted(set(ext["cls"].tolist()))},
    }
    _log(f"photos: {len(part.label)} train photos with a hand found")
    small_found: dict[str, int] = {}
    for height in cfg.small_photo_heights:
        small = ds.extract_photo_landmarks(photos, cache_dir / f"photos_small{height}.npz", small_height=height,
                                           only_split="train", progress=progress)
        part = photo_part(small, cfg.folds, corpus.shapes, source="photo_small")
        corpus.add(part)
        small_found[str(height)] = len(part.label)
        _log(f"photos shrunk to {height} px: a hand found in {len(part.label)} of {len(small['hash'])}")
    if cfg.small_photo_heights:
        corpus.photo_info["small_copies"] = {
            "box_heights_px": list(cfg.small_photo_heights),
            "preparation": [ds.small_view_key(h) for h in cfg.small_photo_heights],
            "how": "dataset.small_hand_view: the train photo shrunk to that hand height, JPEG q70, one MediaPipe "
            "attempt in a replicate-padded window; same fold as its photo",
            "with_a_hand_found": small_found,
        }


# -- fitting and validation ---------------------------------------------------------------------------------------


def fit_models(trainer: _Trainer, corpus: Corpus, folds: Sequence[int],
               quiet: bool) -> tuple[list[torch.nn.Module], list[list[torch.nn.Module]], np.ndarray]:
    """The final model (every row trained on) and one model per fold (without that fold's rows), with the fold
    models' out-of-fold shape logits (zeros where there are no folds)."""
    from tqdm import tqdm

    cfg = trainer.cfg
    data, use = corpus.data, corpus.use
    bar = tqdm(total=cfg.epochs * (len(folds) + 1), desc="training", unit="epoch", disable=quiet)
    oof_logits = np.zeros((len(data.label), len(corpus.shapes)))
    fold_models = []
    for k in folds:
        bar.set_postfix_str(f"fold {k + 1}/{cfg.folds}")
        held = data.fold == k
        fit = use & ~held
        model = trainer.fit(data.feat[fit], data.shape[fit], seed=cfg.seed + 1 + k, progress=bar,
                            keep_depth=data.needs_depth[fit])
        oof_logits[held] = trainer.logits(model, data.feat[held])
        fold_models.append(model)
    bar.set_postfix_str("final model")
    final = trainer.fit(data.feat[use], data.shape[use], seed=cfg.seed, progress=bar,
                        keep_depth=data.needs_depth[use])
    bar.close()
    return final, fold_models, oof_logits


def validate(corpus: Corpus, oof_logits: np.ndarray, temperature: float, n_folds: int) -> dict:
    """The out-of-fold figures of every part of the data, as `skyhand eval` scores them."""
    from offline import evaluate as ev

    data, classes = corpus.data, corpus.classes
    probs = label_probs(oof_logits, data.feat, temperature)
    pred = [classes[i] for i in probs.argmax(axis=1)]
    score = probs.max(axis=1)
    validation: dict = {"protocol": (
        f"group {n_folds}-fold: CSV groups (and --extra groups) dealt into folds (person-disjoint), train "
        "photos into folds by hash; each row scored by the fold model trained without its fold; held-out rows "
        "not augmented. Photo rows here are only those where MediaPipe found a hand (landmark-level), unlike "
        "`eval photos`. landmarks_csv scores every scorable CSV row (the evaluation contract), "
        "landmarks_csv_consistent only the rows whose geometry agrees with their label (the rows trained on)."
    ), "temperature": temperature}
    n_csv = len(corpus.rows.target)
    is_csv = data.source == "csv"
    sets = (
        ("landmarks_csv", is_csv),
        ("landmarks_csv_consistent", is_csv & np.concatenate([corpus.consistent, np.ones(len(data.label) - n_csv,
                                                                                           dtype=bool)])),
        ("extra_csv", data.source == "extra"),
        ("train_photos_landmarks", data.source == "photo"),
        ("train_photos_small_landmarks", data.source == "photo_small"),
    )
    for name, sel in sets:
        if not sel.any():
            continue
        idx = np.nonzero(sel)[0]
        rep = ev.score(list(data.label[sel]), [pred[i] for i in idx], score[sel])
        rep["floors"] = floor_table(probs[sel], list(data.label[sel]), classes)
        validation[name] = rep
        _log(f"out-of-fold, {name}:\n" + ev.format_table(rep) + "\n" + ev.summary_line(rep))
    return validation


def write_fold_models(corpus: Corpus, fold_models: Sequence[object], oof_logits: np.ndarray, temperature: float,
                      cv_dir: Path) -> None:
    """Each fold's model with the groups it never saw (for `skyhand eval landmarks --cv`), and the out-of-fold
    logits of the real rows."""
    data, n_real = corpus.data, corpus.n_real
    for k, model in enumerate(fold_models):
        fdir = cv_dir / f"fold{k}"
        write_model(fdir, model, temperature, corpus.classes)
        groups = sorted(set(data.group[(data.fold == k) & np.isin(data.source, ("csv", "extra"))].tolist()))
        (fdir / "heldout_groups.json").write_text(json.dumps(groups) + "\n", encoding="utf-8")
    np.savez_compressed(cv_dir / "oof.npz", logits=oof_logits[:n_real], feat=data.feat[:n_real],
                        label=data.label[:n_real], source=data.source[:n_real], group=data.group[:n_real],
                        fold=data.fold[:n_real], use=corpus.use[:n_real], temperature=temperature,
                        classes=np.array(corpus.classes))


# -- the model card -----------------------------------------------------------------------------------------------


def model_card(onnx_path: Path, corpus: Corpus, cfg: TrainConfig, temperature: float, validation: dict | None,
               csv_path: Path, *, keep_inconsistent: bool, framework: str, seconds: float) -> dict:
    onnx_sha = ds.file_sha256(onnx_path)
    return {
        "model": MODEL_FILE,
        "sha256": onnx_sha,
        "model_hash": onnx_sha[:12],
        "size_bytes": onnx_path.stat().st_size,
        "date": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        "labels": list(corpus.classes),
        "input": {"name": "features", "shape": ["N", F.N_INPUT], "layout": (
            "kz42+z (features.hand_features): 42 kz42 values, 21 landmark depths (MediaPipe z minus the wrist's, "
            "divided by the kz42 divisor), 1 has-depth flag; GestureClassifier pads a 42-wide kz42 row with "
            "'no depth' (flag 0)")},
        "output": {"name": "probs", "shape": ["N", len(corpus.classes)], "kind": "softmax (rows sum to 1)"},
        "feature_convention": "mirrored (selfie) frame: negative x = the user's own left; "
        "unmirrored cameras negate x (kz42_features(mirrored=False)); depth is not changed by mirroring",
        "method": _card_method(corpus.shapes, cfg, temperature),
        "data": _card_data(corpus, csv_path, keep_inconsistent),
        "training": {
            "framework": framework,
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
            "seconds": seconds,
        },
        "validation": validation,
        "operating_point": OPERATING_POINT,
        "known_limits": KNOWN_LIMITS,
        "evaluation": {
            "how": "`python -m offline.evaluate {landmarks,photos,range} ... --card "
            "models/gesture_model_card.json` scores the shipped model on held-out data and records its figures "
            "here under `results` (only while the card's sha256 is the model's)",
            "results": {},
        },
    }


def _card_method(shapes: Sequence[str], cfg: TrainConfig, temperature: float) -> dict:
    return {
        "shapes": list(shapes),
        "shape_features": "hand mirrored to one handedness (sign of the 2-D cross product of wrist->middle "
        "knuckle and pinky->index knuckle), rotated so wrist->middle knuckle points up, scaled so the farthest "
        "landmark is at 1; 21 x, 21 y and the 10 finger-tip distances; then the 21 depths on the same scale "
        "(zero without depth) and the has-depth flag. Depth is what tells the palm from the back of the hand "
        "(HaGRID stop_inverted, peace_inverted are `other`): fingers curl towards the palm side. Only the photo "
        "rows have depth; half of their augmented copies drop it, so the model also works without (CSV rows).",
        "direction_rules": {
            "pointing": "index 5->8: within 45° of up -> pointing_up; 45-135° -> point_left_user (x<0, the "
            "user's own left in the mirrored convention) / point_right_user; pointing down -> other",
            "thumb": f"palm centre (mean of knuckles 5, 9, 13, 17) -> thumb tip 4: within {S.THUMB_MAX_DEG}° of "
            "up -> thumbs_up, of down -> thumbs_down, else (sideways) -> other",
            "palm_and_victory": f"wrist->middle knuckle within {S.PALM_MAX_DEG}° of up, else other "
            "(fingers down)",
            "softness": f"logistic in the cosines, sharpness {S.GATE_K}",
            "user_classes": "no rule: the shape probability is the label probability",
        },
        "temperature": temperature,
        "architecture": (f"{cfg.ensemble} x " if cfg.ensemble > 1 else "") + f"MLP {S.N_SHAPE_FEATURES_Z}-"
        + "-".join(str(h) for h in cfg.hidden) + f"-{len(shapes)}"
        + (" (mean of the members' shape logits)" if cfg.ensemble > 1 else ""),
        "handedness": "not used: the photo landmark cache holds no handedness, and depth already separates "
        "palm from back on the photos",
    }


def _card_data(corpus: Corpus, csv_path: Path, keep_inconsistent: bool) -> dict:
    rows, consistent = corpus.rows, corpus.consistent
    return {
        "landmarks_csv": {
            "file": f"$SKYHAND_DATA/{ds.CSV_REL.as_posix()}",
            "sha256": ds.file_sha256(csv_path),
            "rows_scorable": len(rows.target),
            "rows_trained_on": int(corpus.use[: len(rows.target)].sum()),
            "skipped": rows.skipped,
            "geometry_inconsistent_not_trained_on": 0 if keep_inconsistent else int((~consistent).sum()),
            "geometry_rule": "dataset.geometry_consistent: finger f extended when |tip-wrist| > |pip-wrist| and "
            "> 1.25 |mcp-wrist| (landmarks/README.md's rule, per row); open_palm needs >= 3 of index..pinky out, "
            "fist and thumbs_up/down <= 1, pointing the index and <= 1 other, victory index+middle and <= 1 of "
            "ring/pinky; other is never excluded. These rows are still scored in validation.landmarks_csv.",
            "inconsistent_by_group_label": _inconsistent_counts(rows, consistent),
            "groups": sorted(set(rows.group.tolist())),
            "shape_mapping": CSV_SHAPE,
            "sideways_thumb_rows_as_thumb_shape": sorted(f"{g}:{r}" for g, r in SIDEWAYS_THUMB_ROWS),
        },
        "extra": corpus.extra_info,
        "photos": corpus.photo_info,
        "hagrid_shape_mapping": HAGRID_SHAPE,
        "never_trained_on": ["photos/ held-out part", "photos_wide/", "scenes/", "the sealed holdout"],
        "licence": "CSV rows: Apache-2.0 keypoint-logger repositories (SOURCES.md); photos: HaGRID CC BY-SA 4.0",
    }


def _inconsistent_counts(rows: ds.LandmarkRows, consistent: np.ndarray) -> dict[str, int]:
    out: dict[str, int] = {}
    for g, r in zip(rows.group[~consistent].tolist(), rows.label_raw[~consistent].tolist(), strict=True):
        out[f"{g}:{r}"] = out.get(f"{g}:{r}", 0) + 1
    return dict(sorted(out.items()))


if __name__ == "__main__":
    sys.exit(main())
