"""`skyhand eval open-set`: how often a hand shape that no training row shows becomes a command.

Leave-one-shape-out on the shared data. Every non-command shape the data names is one *open-set shape*: the
landmark CSV's `label_raw` values whose target is `other` (case folded), and HaGRID's classes that are no command
(call, mute, ok, rock, stop_inverted and `none`). Names for the same shape in the two sources are one shape
(SAME_SHAPE: the CSV's `call_me` is HaGRID's `call`, `horns` is `rock`, `OK`/`ok` is `ok`; g19's `Left`/`Right` are
one sideways thumb), so "unseen" means unseen in both. For each shape the model is trained with today's recipe
(offline/train.py: CSV + train photos + synthetic fours) on everything except that shape (the synthetic fours go
with `four`), and every row of the shape is scored: the CSV rows, and the photos of that class where MediaPipe
finds a hand (both photo splits: the shape was trained on in neither). A false action is a command class scoring at
or above the commander's floor (0.6), or passing the rejection rule under test.

Beside it, with the same rule: command accuracy out of fold on the 5 folds by recorder (train.py's validation: CSV
groups person-disjoint, train photos by hash), the false-action rate of those folds, and a model trained on
everything scored on the held-out photos (landmark level: photos where MediaPipe finds no hand are left out, so
these are not `skyhand eval photos`' end-to-end figures, which also include the two views and the appearance check).

Every fit's logits and last hidden layer are kept (build/open_set/<run>/, one file a fit, so an interrupted run
goes on where it stopped), and a rejection rule (rejection.py) is scored against all of them in seconds:
`--from-fits` re-scores without training. `--quick` trains 3 epochs on a
quarter of the rows (a check that the whole path runs, not a measurement).

The last line: `unseen_false_action_rate=… worst_shape=… worst_false_action_rate=… command_accuracy=…`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from offline import rejection as R
from offline import shape_model as S
from offline import slots
from shared.vocabulary import GESTURES, OTHER

# CSV label_raw (case folded) or HaGRID class -> the open-set shape it shows.
SAME_SHAPE: dict[str, str] = {
    "call_me": "call",
    "horns": "rock",
    "left": "thumb_sideways",
    "right": "thumb_sideways",
}
# HaGRID classes that are no command (the data README's mapping; `none` = a hand showing no gesture).
HAGRID_OPEN_SET: tuple[str, ...] = ("call", "mute", "ok", "rock", "stop_inverted", "none")
FLOOR = 0.6


def shape_key(name: str) -> str:
    """A CSV label_raw or HaGRID class of a non-command row -> its open-set shape name."""
    k = name.strip().lower().replace(" ", "_")
    return SAME_SHAPE.get(k, k)


class Model(Protocol):
    """A fitted shape model as the protocol reads it: shape logits and the last hidden layer of kz42+z rows."""

    def logits(self, feat: np.ndarray) -> np.ndarray: ...
    def hidden(self, feat: np.ndarray) -> np.ndarray: ...


# feat (n, 64), shape index (n,), needs_depth (n,), seed -> a fitted model
FitFn = Callable[[np.ndarray, np.ndarray, np.ndarray, int], Model]


@dataclass
class OpenSetData:
    """Every row the protocol trains on or scores."""

    feat: np.ndarray  # (n, 64) kz42+z
    shape: np.ndarray  # (n,) int: the shape trained on (S.SHAPES order)
    label: np.ndarray  # (n,) str: the label scored (project labels, pointing_any)
    key: np.ndarray  # (n,) str: the open-set shape ("" for a command row)
    fold: np.ndarray  # (n,) int: the recorder fold; -1 = in no fold (held-out photos)
    trainable: np.ndarray  # (n,) bool: may be trained on (train.py's rows; never the held-out photos)
    source: np.ndarray  # (n,) "csv" | "photo" | "photo_heldout" | "synthetic"
    needs_depth: np.ndarray  # (n,) bool: augmentation keeps its depth (train.py)
    # (n,) int8: 1 the palm faces the camera, 0 the back of the hand does, -1 unknown (features.palm_faces_camera
    # from MediaPipe's handedness: photos only; a CSV row has no handedness)
    palm_front: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))
    # (n,) int: the CSV run the row belongs to (consecutive rows of one recorder and label, as its logger wrote
    # them while the key was held: frames of one held hand); -1 = no run (photos, synthetic rows)
    run: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        if len(self.palm_front) != len(self.label):
            self.palm_front = np.full(len(self.label), -1, dtype=np.int8)
        if len(self.run) != len(self.label):
            self.run = np.full(len(self.label), -1, dtype=np.int64)


@dataclass
class Fit:
    """One model's outputs: on the rows it trained on (for calibration) and on the rows it is scored on."""

    name: str  # "fold0".., "shape:<name>", "final"
    train_idx: np.ndarray
    test_idx: np.ndarray
    train_logits: np.ndarray
    train_hidden: np.ndarray
    test_logits: np.ndarray
    test_hidden: np.ndarray


@dataclass
class Fits:
    fits: list[Fit]
    temperature: float
    seconds: float = 0.0
    meta: dict = field(default_factory=dict)


def plan(data: OpenSetData, folds: Sequence[int], shapes: Sequence[str]) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, train rows, scored rows) of every fit: the recorder folds, one per open-set shape, the final model."""
    real = data.source != "synthetic"
    out = []
    for k in folds:
        out.append((f"fold{k}", data.trainable & (data.fold != k), real & (data.fold == k)))
    for s in shapes:
        out.append((f"shape:{s}", data.trainable & (data.key != s), real & (data.key == s)))
    held = data.source == "photo_heldout"
    if held.any():  # without held-out photos (the CSV alone) the final model would score nothing
        out.append(("final", data.trainable, held))
    return [(n, np.nonzero(tr)[0], np.nonzero(te)[0]) for n, tr, te in out]


def _fit_one(data: OpenSetData, fit: FitFn, name: str, tr: np.ndarray, te: np.ndarray, seed: int) -> Fit:
    model = fit(data.feat[tr], data.shape[tr], data.needs_depth[tr], seed)
    return Fit(name, tr, te, model.logits(data.feat[tr]).astype(np.float32), model.hidden(data.feat[tr]),
               model.logits(data.feat[te]).astype(np.float32), model.hidden(data.feat[te]))


def fit_seed(name: str, seed: int, i: int) -> int:
    """train.fit_models' seeds (fold k: seed + 1 + k; the final model: seed), so the fold and final fits are the
    models `skyhand train` makes from the same data; each shape's fit has a seed of its own."""
    if name.startswith("fold"):
        return seed + 1 + int(name[4:])
    return seed if name == "final" else seed + 100 + i


_WORK: tuple[OpenSetData, FitFn] | None = None  # what forked workers read (copy-on-write, never pickled)


def _work(job: tuple[str, np.ndarray, np.ndarray, int]) -> Fit:
    assert _WORK is not None
    return _fit_one(_WORK[0], _WORK[1], *job)


def run_fits(data: OpenSetData, fit: FitFn, folds: Sequence[int], shapes: Sequence[str], seed: int = 1234,
             jobs: int = 1, log: Callable[[str], None] | None = None, store: Path | None = None) -> Fits:
    """Every fit of `plan`, in `jobs` forked processes; the temperature fitted on the folds' out-of-fold logits.
    With `store`, each fit is written there as it is done and a fit already there is read, not made again (so an
    interrupted run goes on where it stopped)."""
    global _WORK
    started = time.perf_counter()
    todo = [(n, tr, te, fit_seed(n, seed, i)) for i, (n, tr, te) in enumerate(plan(data, folds, shapes))]
    done: dict[str, Fit] = {}
    if store is not None:
        for n, tr, te, _ in todo:
            f = read_fit(store, n)
            if f is not None and np.array_equal(f.train_idx, tr) and np.array_equal(f.test_idx, te):
                done[n] = f
    left = [job for job in todo if job[0] not in done]

    def keep(f: Fit) -> None:
        done[f.name] = f
        if store is not None:
            write_fit(store, f)
        if log:
            log(f"fitted {f.name} ({time.perf_counter() - started:.0f} s, {len(done)} of {len(todo)})")

    if jobs > 1 and len(left) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        _WORK = (data, fit)
        try:
            with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("fork")) as pool:
                for fut in as_completed([pool.submit(_work, job) for job in left]):
                    keep(fut.result())
        finally:
            _WORK = None
    else:
        for job in left:
            keep(_fit_one(data, fit, *job))
    fits = [done[n] for n, *_ in todo]
    return Fits(fits, fold_temperature(data, fits), round(time.perf_counter() - started, 1))


def fold_temperature(data: OpenSetData, fits: Sequence[Fit]) -> float:
    """train.fit_temperature on the folds' out-of-fold logits of the real rows trained on (1 without folds)."""
    oof = [f for f in fits if f.name.startswith("fold")]
    if not oof:
        return 1.0
    from offline.train import fit_temperature

    logits = np.concatenate([f.test_logits for f in oof]).astype(np.float64)
    idx = np.concatenate([f.test_idx for f in oof])
    keep = data.trainable[idx]
    return fit_temperature(logits[keep], data.shape[idx][keep])


# -- scoring ---------------------------------------------------------------------------------------------------


def read(data: OpenSetData, fits: Fits, fit: Fit, rule: R.Rule) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(label read, its probability, the rule lets it act) for a fit's scored rows: the label model's best label,
    the rule calibrated on the fit's own training rows."""
    t = fits.temperature
    state = rule.calibrate(R.Outputs.of(fit.train_logits, fit.train_hidden, data.feat[fit.train_idx], t,
                                        data.palm_front[fit.train_idx]), data.shape[fit.train_idx])
    out = R.Outputs.of(fit.test_logits, fit.test_hidden, data.feat[fit.test_idx], t, data.palm_front[fit.test_idx])
    pred = np.array(GESTURES)[out.label_probs.argmax(axis=1)]
    return pred, out.label_probs.max(axis=1), rule.accept(state, out, pred)


def decide(data: OpenSetData, fits: Fits, fit: Fit, rule: R.Rule) -> tuple[np.ndarray, np.ndarray]:
    """(predicted label, acts) for a fit's scored rows: acting when the label is a command scoring at least FLOOR
    that the rule lets through."""
    pred, score, accepted = read(data, fits, fit, rule)
    return pred, (pred != OTHER) & (score >= FLOOR) & accepted


def slot_readings(data: OpenSetData, fits: Fits, rule: R.Rule) -> list[slots.FitReadings]:
    """Each fold's and shape's readings as frames of the commander's slots (offline/slots.py)."""
    out = []
    for f in fits.fits:
        if f.name == "final" or len(f.test_idx) == 0:
            continue
        pred, score, accepted = read(data, fits, f, rule)
        voted = np.where((pred != OTHER) & (score >= FLOOR) & ~accepted, OTHER, pred)
        out.append(slots.FitReadings(f.name, data.label[f.test_idx], data.run[f.test_idx], voted, score))
    return out


def _correct(truth: np.ndarray, pred: np.ndarray, acts: np.ndarray) -> np.ndarray:
    from offline.evaluate import is_correct

    return np.array([is_correct(t, p if a else OTHER) for t, p, a in zip(truth, pred, acts, strict=True)])


def score_rule(data: OpenSetData, fits: Fits, rule: R.Rule) -> dict:
    """The protocol's figures for one rule: per open-set shape, the fold figures and the held-out photos."""
    per_shape: dict[str, dict] = {}
    cmd_ok: list[np.ndarray] = []
    fold_fa: list[np.ndarray] = []
    fold_other_fa: list[np.ndarray] = []
    photos: dict[str, float | int | None] = {}
    for f in fits.fits:
        if len(f.test_idx) == 0:
            continue
        pred, acts = decide(data, fits, f, rule)
        truth = data.label[f.test_idx]
        if f.name.startswith("shape:"):
            src = data.source[f.test_idx]
            read_as = {str(g): int(((pred == g) & acts).sum()) for g in GESTURES if ((pred == g) & acts).any()}
            per_shape[f.name.split(":", 1)[1]] = {
                "n": len(f.test_idx), "n_csv": int((src == "csv").sum()), "n_photo": int((src != "csv").sum()),
                "false_action_rate": round(float(acts.mean()), 4),
                "read_as": dict(sorted(read_as.items(), key=lambda kv: -kv[1])),
            }
            continue
        ok = _correct(truth, pred, acts)
        fa = acts & ~ok
        if f.name == "final":
            cmd = truth != OTHER
            photos = {"n": len(truth), "command_accuracy": round(float(ok[cmd].mean()), 4) if cmd.any() else None,
                      "accuracy": round(float(ok.mean()), 4), "false_action_rate": round(float(fa.mean()), 4)}
            continue
        cmd = truth != OTHER
        cmd_ok.append(ok[cmd])
        fold_fa.append(fa)
        fold_other_fa.append(fa[~cmd])
    rates = [v["false_action_rate"] for v in per_shape.values()]
    worst = max(per_shape, key=lambda k: per_shape[k]["false_action_rate"]) if per_shape else None
    c, fa_all, fa_other = (np.concatenate(xs) if xs else np.zeros(0) for xs in (cmd_ok, fold_fa, fold_other_fa))
    return {
        "rule": rule.name,
        "per_shape": per_shape,
        "unseen_false_action_rate": round(float(np.mean(rates)), 4) if rates else None,
        "worst_shape": worst,
        "worst_false_action_rate": per_shape[worst]["false_action_rate"] if worst else None,
        "command_accuracy": round(float(c.mean()), 4) if len(c) else None,
        "folds_false_action_rate": round(float(fa_all.mean()), 4) if len(fa_all) else None,
        "folds_other_read_as_command": round(float(fa_other.mean()), 4) if len(fa_other) else None,
        "heldout_photos": photos,
    }


def recipe_check(data: OpenSetData, fits: Fits) -> dict:
    """The folds' CSV rows scored as `skyhand train` prints them (every prediction taken, no floor): with the
    same data and seeds these are its out-of-fold `landmarks_csv` figures, so the protocol runs today's recipe."""
    from offline.evaluate import is_correct, is_false_action

    truth: list[str] = []
    pred: list[str] = []
    for f in fits.fits:
        if not f.name.startswith("fold") or len(f.test_idx) == 0:
            continue
        out = R.Outputs.of(f.test_logits, f.test_hidden, data.feat[f.test_idx], fits.temperature)
        csv = data.source[f.test_idx] == "csv"
        truth += data.label[f.test_idx][csv].tolist()
        pred += np.array(GESTURES)[out.label_probs.argmax(axis=1)][csv].tolist()
    if not truth:
        return {}
    return {"csv_rows": len(truth), "temperature": round(fits.temperature, 4),
            "csv_accuracy": round(float(np.mean([is_correct(t, p) for t, p in zip(truth, pred, strict=True)])), 4),
            "csv_false_action_rate": round(float(np.mean([is_false_action(t, p)
                                                          for t, p in zip(truth, pred, strict=True)])), 4)}


def summary_line(rep: dict) -> str:
    return (f"unseen_false_action_rate={rep['unseen_false_action_rate']} worst_shape={rep['worst_shape']} "
            f"worst_false_action_rate={rep['worst_false_action_rate']} command_accuracy={rep['command_accuracy']} "
            f"folds_false_action_rate={rep['folds_false_action_rate']} "
            f"heldout_photos_false_action_rate={rep['heldout_photos'].get('false_action_rate')} "
            f"heldout_photos_command_accuracy={rep['heldout_photos'].get('command_accuracy')} rule={rep['rule']}")


def format_table(reports: Sequence[dict]) -> str:
    """Per shape, one false-action column per rule; then mean, worst and the command figures."""
    shapes = list(reports[0]["per_shape"])
    ws = [max(16, len(r["rule"]) + 2) for r in reports]
    head = f"{'shape':<16}{'n csv':>7}{'n photo':>8}" + "".join(f"{r['rule']:>{w}}" for r, w in zip(reports, ws,
                                                                                                   strict=True))
    lines = [head]

    def cells(values: Sequence[object]) -> str:
        return "".join(f"{_fmt(v):>{w}}" for v, w in zip(values, ws, strict=True))

    for s in shapes:
        v = reports[0]["per_shape"][s]
        lines.append(f"{s:<16}{v['n_csv']:>7}{v['n_photo']:>8}"
                     + cells([r["per_shape"][s]["false_action_rate"] for r in reports]))
    for label, key in (("mean", "unseen_false_action_rate"), ("worst", "worst_false_action_rate"),
                       ("command acc", "command_accuracy"), ("folds FAR", "folds_false_action_rate")):
        lines.append(f"{label:<31}" + cells([r[key] for r in reports]))
    for label, key in (("photos cmd acc", "command_accuracy"), ("photos FAR", "false_action_rate")):
        lines.append(f"{label:<31}" + cells([r["heldout_photos"].get(key) for r in reports]))
    lines.append(f"{'worst shape':<31}" + cells([r["worst_shape"] for r in reports]))
    return "\n".join(lines)


def _fmt(v: object) -> str:
    return "-" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v)


# -- saving and loading fits ------------------------------------------------------------------------------------


_FIT_ARRAYS = ("train_idx", "test_idx", "train_logits", "train_hidden", "test_logits", "test_hidden")


def _fit_file(store: Path, name: str) -> Path:
    return store / (name.replace(":", "--") + ".npz")


def write_fit(store: Path, f: Fit) -> None:
    store.mkdir(parents=True, exist_ok=True)
    tmp = _fit_file(store, f.name).with_suffix(".tmp.npz")
    np.savez(tmp, **{k: getattr(f, k) for k in _FIT_ARRAYS})
    tmp.replace(_fit_file(store, f.name))


def read_fit(store: Path, name: str) -> Fit | None:
    path = _fit_file(store, name)
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        return Fit(name, *(z[k] for k in _FIT_ARRAYS))


def load_fits(data: OpenSetData, store: Path, folds: Sequence[int], shapes: Sequence[str]) -> Fits:
    """The fits of `plan` kept in `store` (those not there are left out: a partial table)."""
    fits = [f for n, *_ in plan(data, folds, shapes) if (f := read_fit(store, n)) is not None]
    if not fits:
        raise FileNotFoundError(f"no fits in {store} (run without --from-fits first)")
    return Fits(fits, fold_temperature(data, fits))


# -- the shared data with today's recipe ------------------------------------------------------------------------


def shared_data(data_dir: Path, cache_dir: Path, *, photos: bool = True, quick: bool = False,
                negatives: str = "") -> tuple[OpenSetData, list[str]]:
    """The training corpus of `skyhand train` (train.assemble) with each row's open-set shape, plus the photos of
    the held-out split; and the open-set shapes found, in a fixed order."""
    from offline import dataset as ds
    from offline import train as T
    from services.vision_worker import features as F
    from shared.vocabulary import gesture_of_hagrid

    rows = ds.read_landmarks_csv(data_dir / ds.CSV_REL)
    cfg = T.TrainConfig()
    options = T.TrainOptions(photos=photos, quiet=True)
    corpus = T.assemble(rows, None, options, cfg, data_dir, cache_dir)
    d = corpus.data
    n_csv = len(rows.target)
    key = np.full(len(d.label), "", dtype=object)
    other_csv = rows.target == OTHER
    key[:n_csv][other_csv] = [shape_key(r) for r in rows.label_raw[other_csv]]
    heldout = None
    if photos:
        ext = ds.extract_photo_landmarks(ds.list_photos(data_dir / ds.PHOTOS_REL), cache_dir / "photos.npz",
                                         progress=False)
        cls_of = dict(zip(ext["hash"].tolist(), ext["cls"].tolist(), strict=True))
        front = palm_front(ext)
        front_of = dict(zip(ext["hash"].tolist(), front.tolist(), strict=True))
        is_photo = d.source == "photo"
        key[is_photo] = [shape_key(cls_of[h]) if gesture_of_hagrid(cls_of[h]) == OTHER else ""
                         for h in d.photo_hash[is_photo]]
        sel = (ext["split"] == "heldout") & ext["found"]
        cls = ext["cls"][sel]
        heldout = (F.hand_batch(list(ext["points"][sel]), mirrored=False), cls, front[sel])
    key[d.source == "synthetic"] = "four"
    front_rows = np.full(len(d.label), -1, dtype=np.int8)
    if photos:
        is_photo = d.source == "photo"
        front_rows[is_photo] = [front_of[h] for h in d.photo_hash[is_photo]]
    run = np.full(len(d.label), -1, dtype=np.int64)
    run[:n_csv] = csv_runs(rows.group, rows.label_raw)
    data = OpenSetData(feat=d.feat, shape=d.shape, label=d.label, key=key.astype(str), fold=d.fold,
                       trainable=corpus.use, source=d.source, needs_depth=d.needs_depth, palm_front=front_rows,
                       run=run)
    if negatives:
        real = np.nonzero(corpus.use & (d.source != "synthetic"))[0]
        neg, made_from = R.synthetic_negatives(d.feat[real], d.shape[real], np.random.default_rng(cfg.seed),
                                               negatives)
        n = len(neg)
        # Each keeps the fold of the hand it was made from, so the recorder folds stay person-disjoint.
        data = _append(data, OpenSetData(
            feat=neg, shape=np.full(n, S.SHAPES.index("other")), label=np.full(n, OTHER),
            key=np.full(n, "synthetic_negative"), fold=d.fold[real][made_from],
            trainable=np.ones(n, dtype=bool), source=np.full(n, "synthetic"), needs_depth=np.zeros(n, dtype=bool)))
    if heldout is not None:
        feat, cls, held_front = heldout
        n = len(cls)
        data = _append(data, OpenSetData(
            feat=feat, shape=np.array([S.SHAPES.index(T.HAGRID_SHAPE.get(c, "other")) for c in cls]),
            label=np.array([gesture_of_hagrid(c) for c in cls]),
            key=np.array([shape_key(c) if gesture_of_hagrid(c) == OTHER else "" for c in cls]),
            fold=np.full(n, -1), trainable=np.zeros(n, dtype=bool), source=np.full(n, "photo_heldout"),
            needs_depth=np.array([c.endswith("_inverted") for c in cls]), palm_front=held_front))
    if quick:
        keep = np.arange(len(data.label)) % 4 == 0
        data = OpenSetData(*(getattr(data, k)[keep] for k in OpenSetData.__dataclass_fields__))
    real = data.source != "synthetic"
    shapes = sorted({k for k in data.key[real].tolist() if k and k != "synthetic_negative"})
    return data, shapes


def csv_runs(group: np.ndarray, label_raw: np.ndarray) -> np.ndarray:
    """(n,) run number of each CSV row: a new run wherever the recorder or the label changes from the row before."""
    change = np.ones(len(group), dtype=bool)
    change[1:] = (group[1:] != group[:-1]) | (label_raw[1:] != label_raw[:-1])
    return np.cumsum(change) - 1


def palm_front(ext: dict[str, np.ndarray]) -> np.ndarray:
    """(n,) int8 per extracted photo: 1 the palm faces the camera, 0 the back of the hand, -1 unknown."""
    from services.vision_worker.features import palm_faces_camera

    out = np.full(len(ext["hash"]), -1, dtype=np.int8)
    for i, (found, pts, hand) in enumerate(zip(ext["found"], ext["points"], ext["handedness"], strict=True)):
        faces = palm_faces_camera(pts, str(hand)) if found else None
        if faces is not None:
            out[i] = int(faces)
    return out


def _append(a: OpenSetData, b: OpenSetData) -> OpenSetData:
    return OpenSetData(*(np.concatenate([getattr(a, k), getattr(b, k)]) for k in OpenSetData.__dataclass_fields__))


class _TorchModel:
    def __init__(self, trainer: object, members: list) -> None:
        self.trainer, self.members = trainer, members

    def logits(self, feat: np.ndarray) -> np.ndarray:
        return self.trainer.logits(self.members, feat)  # type: ignore[attr-defined]

    def hidden(self, feat: np.ndarray) -> np.ndarray:
        import torch

        from services.vision_worker import features as F

        x = torch.from_numpy(S.shape_features(F.pad_to_input(feat)))
        with torch.no_grad():
            return np.mean([m[:-1](x).numpy() for m in self.members], axis=0).astype(np.float32)


def torch_fit(quick: bool) -> FitFn:
    """Today's trainer (train._Trainer, TrainConfig's recipe); --quick: 3 epochs, 1 augmented copy."""
    from offline import train as T

    cfg = T.TrainConfig(epochs=3, aug_copies=1) if quick else T.TrainConfig()

    def fit(feat: np.ndarray, shape: np.ndarray, needs_depth: np.ndarray, seed: int) -> Model:
        trainer = T._Trainer(cfg, len(S.SHAPES))
        return _TorchModel(trainer, trainer.fit(feat, shape, seed=seed, keep_depth=needs_depth))

    return fit


# -- command line -------------------------------------------------------------------------------------------------


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="skyhand eval open-set", description=__doc__.splitlines()[0])
    p.add_argument("--data", help="shared data folder (default: $SKYHAND_DATA or ../shared/data)")
    p.add_argument("--cache", type=Path, default=None, help="photo landmark cache (default: build/landmark_cache/)")
    p.add_argument("--fits", type=Path, default=None, help="where the fits are kept (default: build/open_set/)")
    p.add_argument("--from-fits", action="store_true", help="score the kept fits again, train nothing")
    p.add_argument("--rules", default="floor", help=f"rejection rules to score, comma-separated: {R.RULE_HELP}")
    p.add_argument("--negatives", default="", help=f"add synthetic negatives to training: {R.NEGATIVES_HELP}")
    p.add_argument("--no-photos", action="store_true", help="the landmark CSV only")
    p.add_argument("--quick", action="store_true", help="3 epochs on a quarter of the rows: a check, not a figure")
    p.add_argument("--jobs", type=int, default=1, help="fits in parallel (forked processes)")
    p.add_argument("--slots", action="store_true", help="also the commander's vote over slots of the CSV's runs "
                   "(offline/slots.py)")
    p.add_argument("--json", type=Path, default=None, help="write every rule's report here")
    return p


def main(argv: list[str] | None = None) -> int:
    from offline import dataset as ds
    from shared.config import REPO_ROOT

    args = build_parser().parse_args(argv)
    try:
        rules = [R.parse_rule(r) for r in args.rules.split(",") if r.strip()]
        if args.negatives:
            R.check_negatives(args.negatives)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    data_dir = ds.resolve_data_dir(args.data)
    if not (data_dir / ds.CSV_REL).is_file():
        print(f"error: {data_dir / ds.CSV_REL} not found; set SKYHAND_DATA to the shared data folder", file=sys.stderr)
        return 2
    cache = args.cache or REPO_ROOT / "build" / "landmark_cache"
    tag = ("quick" if args.quick else "full") + ("-csv" if args.no_photos else "") + \
        (f"-neg-{args.negatives.replace(',', '-')}" if args.negatives else "")
    store = (args.fits or REPO_ROOT / "build" / "open_set") / tag
    data, shapes = shared_data(data_dir, cache, photos=not args.no_photos, quick=args.quick,
                               negatives=args.negatives)
    if args.from_fits:
        try:
            fits = load_fits(data, store, range(5), shapes)
        except FileNotFoundError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    else:
        fits = run_fits(data, torch_fit(args.quick), range(5), shapes, jobs=max(1, args.jobs),
                        log=lambda m: print(m, file=sys.stderr, flush=True), store=store)
    fits.meta = {"shapes": shapes, "quick": args.quick, "photos": not args.no_photos, "negatives": args.negatives,
                 "fits": [f.name for f in fits.fits], "seconds": fits.seconds}
    reports = [score_rule(data, fits, r) for r in rules]
    if args.slots:
        for rule, rep in zip(rules, reports, strict=True):
            rep["slots"] = slots.score_slots(slot_readings(data, fits, rule))
    check = recipe_check(data, fits)
    print(f"folds, CSV rows, no floor (as `skyhand train` prints them): {check}", file=sys.stderr)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"temperature": fits.temperature, "meta": fits.meta, "recipe_check": check,
                                         "reports": reports}, indent=2) + "\n", encoding="utf-8")
    print(format_table(reports))
    if args.slots:
        print(slots.format_slots(reports))
    for rep in reports[:-1]:
        print(summary_line(rep))
    print(summary_line(reports[-1]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
