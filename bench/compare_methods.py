#!/usr/bin/env python3
"""The paper's comparative study, reproduced: four hand classifiers (and the production one) on the same detections.

Methods (offline/methods/compared.py): 1. landmarks (kz42) → keypoint MLP; 2. the paper's method,
landmark skeleton on a blank 224×224 image → CNN; 3. raw hand crop → CNN; 4. skin-segmented crop → CNN;
5. Skyhand's current model (models/gesture_classifier.onnx). All share one MediaPipe detection per image; 1-4 are
trained here on the same photos (the training split of photos/, `dataset.photo_split`), cached under OUT/models/.

Scored like `skyhand eval` (evaluate.score; class mapping of evaluate.py): held-out photos/ (the photo_split
held-out part, less any photo the production model lists as trained on), photos_wide/ (other people), and the range
protocol of `skyhand eval range` over scenes/ (whole 1280×720 frames, JPEG q70, two hands, no ROI tracking).

Usage: .venv/bin/python bench/compare_methods.py [--quick] [--out build/compare] [--train] [--threads 2]
Writes OUT/results.json, OUT/comparison_table.md, OUT/accuracy_vs_distance.png; a full run also copies the PNG to
docs/img/ and the tables into docs/comparison.md (between its markers) unless --no-docs. The last line printed is
key=value pairs for machines to read. Needs the training extra (torch).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from offline import dataset as ds
from offline import evaluate as ev
from offline.methods import compared as cm
from offline.methods import data as md
from offline.methods.base import HandMethod, HandSample
from offline.methods.render import CROP_PAD, CROP_SIZE, SKELETON_SIZE
from shared.config import REPO_ROOT, data_dir, models_dir
from shared.vocabulary import NO_HAND, OTHER, PHOTO_GESTURES, gesture_of_hagrid

DISTANCES = (1, 2, 3, 5, 8, 10, 12, 15)
DOC = REPO_ROOT / "docs" / "comparison.md"
DOC_PNG = REPO_ROOT / "docs" / "img" / "accuracy_vs_distance.png"
MARK_START = "<!-- compare_methods:start -->"
MARK_END = "<!-- compare_methods:end -->"
SHORT = {"mlp": "1. landmarks → MLP", "skeleton_cnn": "2. skeleton image → CNN (paper)",
         "crop_cnn": "3. hand crop → CNN", "skin_cnn": "4. skin segmentation → CNN",
         "skyhand": "Skyhand (current model)"}


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# -- data -------------------------------------------------------------------------------------------------------


def select_photos(photos: list[ds.Photo], per_class: int | None) -> list[ds.Photo]:
    """All photos, or (quick) the first `per_class` of every class in the sorted listing."""
    if per_class is None:
        return photos
    out: list[ds.Photo] = []
    seen: dict[str, int] = {}
    for ph in photos:
        if seen.get(ph.hagrid_class, 0) < per_class:
            out.append(ph)
            seen[ph.hagrid_class] = seen.get(ph.hagrid_class, 0) + 1
    return out


def training_indices(ext: dict[str, np.ndarray], max_train: int, seed: int) -> list[int]:
    """Training split photos with a hand found, at most max_train / classes per HaGRID class (random, fixed seed)."""
    ok = np.nonzero((ext["split"] == "train") & ext["found"])[0]
    classes = sorted(set(ext["cls"][ok].tolist()))
    cap = max(1, max_train // max(1, len(classes))) if max_train else None
    rng = np.random.default_rng(seed)
    out: list[int] = []
    for c in classes:
        idx = ok[ext["cls"][ok] == c]
        if cap is not None and len(idx) > cap:
            idx = np.sort(rng.choice(idx, cap, replace=False))
        out += idx.tolist()
    return sorted(out)


def is_validation(h: str) -> bool:
    """About 10 % of the training photos, by hash (independent of photo_split's digits), for early stopping."""
    return int(h[8:16], 16) % 10 == 0


def labels_of(classes: list[str]) -> np.ndarray:
    return np.array([PHOTO_GESTURES.index(gesture_of_hagrid(c)) for c in classes], dtype=np.int64)


# -- methods ----------------------------------------------------------------------------------------------------


def get_method(cls: type[cm.TorchMethod], model_dir: Path, train: md.PhotoSet, val: md.PhotoSet,
               cfg: cm.FitConfig, retrain: bool) -> tuple[cm.TorchMethod, bool]:
    """The cached model if it was trained on the same photos with the same settings, else train and cache it."""
    key = cm.config_hash(cls.key, train.hashes, val.hashes, cfg.__dict__, CROP_SIZE, CROP_PAD, SKELETON_SIZE,
                         getattr(cls, "channels", None))
    path = model_dir / f"{cls.key}.pt"
    if path.is_file() and not retrain:
        try:
            m, meta = cls.load(path)
            if meta.get("train_key") == key:
                return m, False
        except (ValueError, RuntimeError, KeyError) as exc:
            log(f"{path}: {exc}; retraining")
    m = cls()
    tr = [s for s in train.samples if s is not None]
    va = [s for s in val.samples if s is not None]
    m.fit(tr, labels_of(train.classes), va, labels_of(val.classes), cfg, progress=log, tqdm_desc=f"train {cls.key}")
    m.save(path, {"train_key": key, "n_train": len(tr), "n_val": len(va)})
    return m, True


def hand_predictions(method: HandMethod, samples: list[HandSample]) -> tuple[list[tuple[str, float]], float]:
    t0 = time.perf_counter()
    preds = method.predict_samples(samples)
    ms = (time.perf_counter() - t0) * 1000.0 / max(1, len(samples))
    return preds, ms


def photo_scores(method: HandMethod, ps: md.PhotoSet) -> tuple[dict, float]:
    found = [i for i, s in enumerate(ps.samples) if s is not None]
    hp, ms = hand_predictions(method, [s for s in ps.samples if s is not None])
    preds: list[str] = [NO_HAND] * len(ps.samples)
    scores = [0.0] * len(ps.samples)
    for i, (g, s) in zip(found, hp, strict=True):
        preds[i], scores[i] = g, s
    return ev.score(ps.truths, preds, scores), ms


def range_scores(method: HandMethod, det: md.RangeDetections, distances: tuple[float, ...]) -> dict:
    hp, _ = hand_predictions(method, det.samples())
    preds, scores = md.range_predictions(det, hp)
    truths = det.truth.tolist()
    rep = ev.score(truths, preds, scores)
    rep["per_distance"] = {}
    for d in distances:
        sel = [i for i in range(len(truths)) if det.distance[i] == d]
        r = ev.score([truths[i] for i in sel], [preds[i] for i in sel], [scores[i] for i in sel]) if sel else None
        rep["per_distance"][f"{d:g}"] = {
            "n": len(sel), "skipped_upscale": det.skipped.get(float(d), 0),
            "hand_px": round(ev.FOCAL_PX * ev.HAND_HEIGHT_M / d, 1),
            "accuracy": r["overall"]["accuracy"] if r else None,
            "false_action_rate": r["overall"]["false_action_rate"] if r else None,
            "no_hand": r["overall"]["no_hand"] if r else 0,
        }
    rep["hand_predictions"] = hp
    return rep


# -- output -----------------------------------------------------------------------------------------------------


def _f(v: object, digits: int = 3) -> str:
    return "–" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))


def markdown_tables(res: dict) -> str:
    ms = res["methods"]
    lines = ["| method | held-out photos: accuracy | macro F1 | false actions | photos_wide: accuracy | macro F1 | "
             "false actions | range (all distances): accuracy | false actions | hand located: accuracy | "
             "false actions | train s | classify ms/hand |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k, m in ms.items():
        h, w, r = m["photos"], m["photos_wide"], m["range"]
        lines.append(f"| {SHORT[k]} | {_f(h['accuracy'])} | {_f(h['macro_f1'])} | {_f(h['false_action_rate'])} | "
                     f"{_f(w['accuracy'])} | {_f(w['macro_f1'])} | {_f(w['false_action_rate'])} | "
                     f"{_f(r['accuracy'])} | {_f(r['false_action_rate'])} | {_f(m['located']['accuracy'])} | "
                     f"{_f(m['located']['false_action_rate'])} | {_f(m.get('train_s'), 0)} | "
                     f"{_f(m['classify_ms'], 2)} |")
    n = res["n"]
    lines.append(f"| n | {n['photos']} | | | {n['photos_wide']} | | | {n['range']} | | {n['range']} | | | |")
    pd = res["range_distances"]
    for name, caption in (("range", "Range protocol (`skyhand eval range`: whole 1280×720 frame): accuracy by "
                                    "distance, false-action rate in brackets"),
                          ("located", "Hand located (the pipeline's `track_hint` ROI around the labelled hand, "
                                      "same frames): accuracy by distance, false-action rate in brackets")):
        first = next(iter(ms.values()))[f"{name}_per_distance"]
        lines += ["", caption + ":", "", "| method | " + " | ".join(f"{d} m" for d in pd) + " |",
                  "|---|" + "---|" * len(pd),
                  "| hand height, px | " + " | ".join(f"{first[d]['hand_px']:g}" for d in pd) + " |",
                  "| frames scored (n) | " + " | ".join(str(first[d]["n"]) for d in pd) + " |",
                  "| hands found by MediaPipe | " + " | ".join(_f(res[f"{name}_found"][d], 2) for d in pd) + " |"]
        for k, m in ms.items():
            rpd = m[f"{name}_per_distance"]
            cells = [f"{_f(rpd[d]['accuracy'], 2)} ({_f(rpd[d]['false_action_rate'], 2)})" for d in pd]
            lines.append(f"| {SHORT[k]} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pd = res["range_distances"]
    x = [float(d) for d in pd]
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6), sharey=True)
    styles = {"mlp": "o-", "skeleton_cnn": "s-", "crop_cnn": "^-", "skin_cnn": "v-", "skyhand": "D--"}
    panels = (("range", "Range protocol: whole 1280×720 frame"), ("located", "Hand located (ROI hint)"))
    for ax, (name, title) in zip(axes, panels, strict=True):
        for k, m in res["methods"].items():
            pdm = m[f"{name}_per_distance"]
            acc = [np.nan if pdm[d]["accuracy"] is None else pdm[d]["accuracy"] for d in pd]
            ax.plot(x, acc, styles.get(k, "o-"), label=SHORT[k], markersize=4)
        ax.plot(x, [np.nan if res[f"{name}_found"][d] is None else res[f"{name}_found"][d] for d in pd], ":",
                color="grey", label="hands found (MediaPipe)")
        ax.plot(x, [np.nan if res["all_none"][d] is None else res["all_none"][d] for d in pd], "--", color="black",
                linewidth=0.8, label="never answering (all 'none')")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("distance, m (Tello camera)")
        ax.set_xticks(x)
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("accuracy")
    axes[1].legend(fontsize=7, loc="lower left")
    fig.suptitle(res.get("title", ""), fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def update_doc(table_md: str) -> bool:
    if not DOC.is_file():
        return False
    text = DOC.read_text(encoding="utf-8")
    a, b = text.find(MARK_START), text.find(MARK_END)
    if a < 0 or b < a:
        return False
    DOC.write_text(text[: a + len(MARK_START)] + "\n" + table_md + text[b:], encoding="utf-8")
    return True


# -- main -------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a few photos and scenes, one epoch (the test's smoke run)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default build/compare, quick: "
                   "build/compare_quick)")
    p.add_argument("--train", action="store_true", help="retrain methods 1-4 even if a cached model fits")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: on two cores shared with "
                   "other work, two threads ran a step 1.5-200× slower)")
    p.add_argument("--max-train", type=int, default=4000, help="training photos, spread over the classes "
                   "(0 = all; default 4000)")
    p.add_argument("--distances", type=ev.distances_arg, default=list(DISTANCES), metavar="D1,D2,...")
    p.add_argument("--no-docs", action="store_true", help="do not touch docs/ (a full run updates them)")
    p.add_argument("--task", type=Path, default=None, help="hand_landmarker.task (default: models/)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


@dataclass
class PhotoSets:
    """The photo samples every method shares: trained on (fit), early stopping (val), and scored (held, wide)."""

    fit: md.PhotoSet
    val: md.PhotoSet
    held: md.PhotoSet  # the held-out part of photos/, less the photos the production model trained on
    wide: md.PhotoSet  # photos_wide/: other people
    held_trained_by_production: int  # held-out photos left out because the production model trained on them


def photo_sets(root: Path, task: Path, args: argparse.Namespace, lm_cache: Path, progress: bool) -> PhotoSets:
    """One MediaPipe pass over the photos (cached), shared by every method."""
    photos = select_photos(ds.list_photos(root / "photos"), 20 if args.quick else None)
    ext = md.extract(photos, lm_cache / "photos.npz", task, progress)
    train_idx = training_indices(ext, 8 * 13 if args.quick else args.max_train, args.seed)
    trained_on = ev.training_photo_hashes(models_dir() / "gesture_classifier.onnx")
    held = [i for i in range(len(photos)) if ext["split"][i] == "heldout"]
    held_keep = [i for i in held if str(ext["hash"][i])[:12] not in trained_on]
    val_idx = [i for i in train_idx if is_validation(str(ext["hash"][i]))] or train_idx[::10]
    val_of = set(val_idx)
    fit_idx = [i for i in train_idx if i not in val_of]
    fit_set = md.photo_set(photos, ext, fit_idx, progress)
    val_set = md.photo_set(photos, ext, val_idx, progress)
    held_set = md.photo_set(photos, ext, held_keep, progress)
    wide = select_photos(ds.list_photos(root / "photos_wide"), 3 if args.quick else None)
    ext_w = md.extract(wide, lm_cache / "photos_wide.npz", task, progress)
    wide_set = md.photo_set(wide, ext_w, list(range(len(wide))), progress)
    n_split = int(((ext["split"] == "train") & ext["found"]).sum())
    log(f"photos: {len(fit_idx)} train + {len(val_idx)} validation (of {n_split} training-split photos with a hand), "
        f"{len(held_keep)} held out ({len(held) - len(held_keep)} left out: the "
        f"production model trained on them), {len(wide)} photos_wide")
    return PhotoSets(fit_set, val_set, held_set, wide_set, len(held) - len(held_keep))


def range_detections(root: Path, task: Path, distances: tuple[float, ...], out: Path, quick: bool,
                     progress: bool) -> dict[str, md.RangeDetections]:
    """One pipeline pass per scene box × distance, whole frame ("range") and hand located ("located"), cached."""
    boxes = ds.read_scenes(root / "scenes")
    if quick:
        boxes = boxes[::25]
    dets: dict[str, md.RangeDetections] = {}
    for name, located in (("range", False), ("located", True)):
        key = md.range_key(boxes, distances, task, CROP_SIZE, CROP_PAD, located)
        cache_file = out / "cache" / f"{name}_{key}.npz"
        det = md.RangeDetections.load(cache_file, key)
        if det is None:
            det = md.detect_range(boxes, distances, task, progress=progress, located=located)
            det.save(cache_file, key)
        else:
            log(f"{name} detections from the cache {cache_file.name}")
        dets[name] = det
    return dets


def trained_methods(sets: PhotoSets, out: Path, args: argparse.Namespace,
                    timings: dict[str, float]) -> list[tuple[HandMethod, float | None]]:
    """Methods 1-4 trained (or loaded) on the same photos, with their training seconds; then the production model."""
    methods: list[tuple[HandMethod, float | None]] = []
    for cls in cm.TRAINED:
        t0 = time.perf_counter()
        cfg = cm.FitConfig(**{**cls.fit_defaults.__dict__, "seed": args.seed})
        if args.quick:
            cfg.max_epochs, cfg.patience = 1, 1
        trained, fresh = get_method(cls, out / "models", sets.fit, sets.val, cfg, args.train)
        t = time.perf_counter() - t0
        timings[f"train_{cls.key}_s"] = t if fresh else 0.0
        rep = trained.fit_report
        log(f"{cls.key}: {'trained' if fresh else 'cached'}, {trained.n_params()} parameters, "
            f"{rep.epochs if rep else '?'} epochs (best {rep.best_epoch if rep else '?'}), "
            f"val_acc {rep.best_val_acc if rep else float('nan'):.3f}, {rep.seconds if rep else 0:.0f} s of training")
        methods.append((trained, rep.seconds if rep else None))
    methods.append((cm.SkyhandMethod(), None))
    return methods


def method_entry(m: HandMethod, train_s: float | None, sets: PhotoSets, dets: dict[str, md.RangeDetections],
                 distances: tuple[float, ...]) -> dict:
    """One method's figures on every set of samples."""
    det = dets["range"]
    hrep, ms = photo_scores(m, sets.held)
    wrep, _ = photo_scores(m, sets.wide)
    rrep = range_scores(m, det, distances)
    lrep = range_scores(m, dets["located"], distances)
    entry = {"title": m.title, "labels": list(m.labels), "train_s": train_s, "classify_ms": round(ms, 3),
             "photos": _overall(hrep), "photos_wide": _overall(wrep), "range": _overall(rrep),
             "range_per_distance": rrep["per_distance"], "located": _overall(lrep),
             "located_per_distance": lrep["per_distance"]}
    if isinstance(m, cm.TorchMethod):
        entry["params"] = m.n_params()
        entry["fit"] = m.fit_report.__dict__ if m.fit_report else None
    elif isinstance(m, cm.SkyhandMethod):
        same = sum(g == p for (g, _), p in zip(rrep["hand_predictions"], det.pipe_gesture.tolist(), strict=True))
        entry["model_hash"] = m.classifier.model_hash
        if det.pipe_model == m.classifier.model_hash:
            entry["matches_pipeline_gestures"] = f"{same}/{len(det.pipe_gesture)}"
            log(f"skyhand row ({m.classifier.model_hash}): on the cached landmarks it gives the pipeline's own "
                f"gesture for {same}/{len(det.pipe_gesture)} range hands")
        else:
            log(f"skyhand row: model {m.classifier.model_hash}; the range cache was made with "
                f"{det.pipe_model or '?'}, so its gestures are not compared")
    return entry


def results_header(sets: PhotoSets, dets: dict[str, md.RangeDetections], distances: tuple[float, ...],
                   args: argparse.Namespace) -> dict:
    """What the results say before any method is scored: sizes, and what MediaPipe alone finds."""
    det = dets["range"]
    res: dict = {"methods": {}, "range_distances": [f"{d:g}" for d in distances], "quick": args.quick,
                 "n": {"photos": len(sets.held.samples), "photos_wide": len(sets.wide.samples),
                       "range": len(det.truth)},
                 "train": {"n_fit": len(sets.fit.hashes), "n_val": len(sets.val.hashes), "max_train": args.max_train,
                           "source": "photos/ training split (dataset.photo_split), landmarks of "
                                     "dataset.extract_photo_landmarks"},
                 "excluded_heldout_trained_by_production": sets.held_trained_by_production,
                 "range_found": {}, "located_found": {}}
    for name, dd in dets.items():
        for d in distances:
            found = [_found_near(dd, int(t)) for t in np.nonzero(dd.distance == d)[0]]
            res[f"{name}_found"][f"{d:g}"] = round(float(np.mean(found)), 4) if found else None
    # Accuracy of a method that never answers (every frame "none"): the share of non-commands.
    res["all_none"] = {f"{d:g}": round(float(np.mean(det.truth[det.distance == d] == OTHER)), 4)
                       if (det.distance == d).any() else None for d in distances}
    return res


def write_results(res: dict, out: Path, update_docs: bool) -> None:
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_tables(res)
    (out / "comparison_table.md").write_text(table, encoding="utf-8")
    (out / "results.json").write_text(json.dumps(res, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    png = out / "accuracy_vs_distance.png"
    plot(res, png)
    if update_docs:
        DOC_PNG.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(png, DOC_PNG)
        if update_doc(table):
            log(f"updated {DOC.relative_to(REPO_ROOT)} and {DOC_PNG.relative_to(REPO_ROOT)}")
    print(table)
    print("timings: " + ", ".join(f"{k} {v:.1f}" for k, v in res["timings_s"].items()))
    print(f"wrote {out}/results.json, comparison_table.md, accuracy_vs_distance.png")
    print(summary_line(res))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    torch.set_num_threads(max(1, args.threads))
    t_all = time.perf_counter()
    timings: dict[str, float] = {}
    root = data_dir()
    if root is None:
        print("error: no shared data (set SKYHAND_DATA)", file=sys.stderr)
        return 2
    out = args.out or (REPO_ROOT / "build" / ("compare_quick" if args.quick else "compare"))
    task = args.task or (models_dir() / "hand_landmarker.task")
    progress = not args.quiet
    distances = tuple(float(d) for d in args.distances)

    t0 = time.perf_counter()
    sets = photo_sets(root, task, args, REPO_ROOT / "build" / "landmark_cache", progress)
    timings["photos_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    dets = range_detections(root, task, distances, out, args.quick, progress)
    timings["range_detect_s"] = time.perf_counter() - t0
    methods = trained_methods(sets, out, args, timings)

    # Score every method on the same samples.
    res = results_header(sets, dets, distances, args)
    t0 = time.perf_counter()
    for m, train_s in methods:
        res["methods"][m.key] = method_entry(m, train_s, sets, dets, distances)
    timings["score_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_all
    res["timings_s"] = {k: round(v, 1) for k, v in timings.items()}
    res["title"] = (f"{'QUICK ' if args.quick else ''}Accuracy vs distance. Methods 1-4 trained on "
                    f"{len(sets.fit.hashes)} photos/ (training split); {res['n']['range']} scene frames; no hand "
                    f"found = 'none' (right for a non-command)")
    write_results(res, out, update_docs=not args.quick and not args.no_docs)
    return 0


def _found_near(det: md.RangeDetections, t: int) -> bool:
    a, n = int(det.first[t]), int(det.count[t])
    hands = [md.Prediction(tuple(det.boxes[i]), "x", 0.0) for i in range(a, a + n)]
    return ev.nearest_hand(hands, (float(det.centre[t, 0]), float(det.centre[t, 1])), float(det.box_h[t]))[0] != NO_HAND


def _overall(rep: dict) -> dict:
    o = rep["overall"]
    return {k: o[k] for k in ("accuracy", "macro_f1", "false_action_rate", "n", "no_hand")}


def summary_line(res: dict) -> str:
    parts = []
    for k, m in res["methods"].items():
        parts += [f"{k}_acc={_f(m['photos']['accuracy'], 4)}", f"{k}_f1={_f(m['photos']['macro_f1'], 4)}",
                  f"{k}_far={_f(m['photos']['false_action_rate'], 4)}",
                  f"{k}_wide_acc={_f(m['photos_wide']['accuracy'], 4)}",
                  f"{k}_range_acc={_f(m['range']['accuracy'], 4)}",
                  f"{k}_loc_acc={_f(m['located']['accuracy'], 4)}",
                  f"{k}_loc@5={_f(m['located_per_distance'].get('5', {}).get('accuracy'), 4)}"]
        parts += [f"{k}_acc@{d}={_f(v['accuracy'], 4)}" for d, v in m["range_per_distance"].items()]
    parts.append(f"total_s={res['timings_s']['total_s']}")
    return " ".join(p.replace("–", "nan") for p in parts)


if __name__ == "__main__":
    sys.exit(main())
