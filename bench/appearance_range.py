#!/usr/bin/env python3
"""How well the appearance classifier (services/vision_worker/appearance.py) reads small, far hands.

a) Held-out photos (photos/ ids NOT in models/gesture_train_photos.txt): each tight crop made into a range crop
   exactly as in training, without the random parts (train_appearance.synth_crop: edge-replicated context, shrunk so
   the hand box is H px tall, JPEG q70), for H = 9, 14, 20, 28, 46 px.
b) scenes/ (whole HaGRID frames) with the range protocol of `skyhand eval range`: for each labelled hand and distance
   d the whole frame is scaled so the box has the pixel height it would have at d on the Tello camera
   (evaluate.range_scale: 0.10 m for a fist, 0.19 m otherwise; skipped above 3× upscaling), put in a black 1280×720
   frame (evaluate.range_frame), JPEG q70 and decoded; then the TRUE box (scaled) is the localisation (an oracle: no
   detector, so an upper bound) and its crop is classified. Reported for the run-time fill of the model card
   ("replicate": the window is the box's pixels with their edge replicated, as in training) and for "image"
   (the real surroundings).
c) Inference time per crop on one thread (onnxruntime intra_op_num_threads=1), p50 and p99 of single-crop calls.

Scoring (evaluate.py's contract): accuracy = right command, or `other` for a non-command; false action = a command
predicted that is not the true one (a command read as another, or a non-command read as a command); predicting
`other` for a command is a miss, not a false action. With a confidence floor F, a prediction under F is `other`.
Note: scenes' `other` holds shapes never trained on (four, three, three2, two_up, peace_inverted, ...).

Usage: .venv/bin/python bench/appearance_range.py [--data DIR] [--model ONNX] [--floor 0.8] [--json OUT]
The last line printed is key=value pairs (units in the keys).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from offline import dataset as ds
from offline.dataset import TRAIN_PHOTOS_FILE, resolve_data_dir
from offline.evaluate import gate, is_correct, is_false_action, range_samples
from offline.train_appearance import load_photos, read_train_ids, synth_crop
from services.vision_worker.appearance import CONTEXT, AppearanceClassifier
from services.vision_worker.classifier import ModelError
from shared.config import models_dir
from shared.vocabulary import OTHER, gesture_of_hagrid

HEIGHTS_PX = (9, 14, 20, 28, 46)
DISTANCES_M = (1, 2, 3, 5, 8, 10, 12, 15)
FLOORS = (0.0, 0.6, 0.8, 0.9)


def rates(truths: Sequence[str], preds: Sequence[str], scores: Sequence[float],
          floor: float) -> tuple[float, float, float]:
    """(accuracy, false-action rate, commands read right) with predictions under `floor` turned into `other`.

    The third figure is the recall of the command samples alone: `other` is about half of both data sets, so a
    model that never acts would still score about 0.5 accuracy and no false action."""
    g = gate(preds, scores, floor)
    acc = float(np.mean([is_correct(t, p) for t, p in zip(truths, g, strict=True)]))
    far = float(np.mean([is_false_action(t, p) for t, p in zip(truths, g, strict=True)]))
    cmd = [is_correct(t, p) for t, p in zip(truths, g, strict=True) if t != OTHER]
    return acc, far, float(np.mean(cmd)) if cmd else float("nan")


def classify(clf: AppearanceClassifier, crops: list[np.ndarray]) -> tuple[list[str], list[float]]:
    out: list[tuple[str, float]] = []
    for i in range(0, len(crops), 256):
        out += clf.predict(np.stack(crops[i : i + 256]))
    return [p for p, _ in out], [s for _, s in out]


def bench_photos(clf: AppearanceClassifier, photos_dir: Path, train_list: Path, context: float,
                 quiet: bool) -> dict:
    held = load_photos(photos_dir, read_train_ids(train_list), "heldout", progress=not quiet)
    truths = [gesture_of_hagrid(c) for c in held.hagrid]
    res: dict = {"n": len(truths), "by_height": {}}
    for h in HEIGHTS_PX:
        crops = [synth_crop(im, h, context=context, size=clf.input_size) for im in held.images]
        preds, scores = classify(clf, crops)
        res["by_height"][h] = {f: rates(truths, preds, scores, f) for f in FLOORS}
    return res


def bench_scenes(clf: AppearanceClassifier, scenes_dir: Path, context: float, fills: Sequence[str],
                 quiet: bool) -> dict:
    from tqdm import tqdm

    boxes = ds.read_scenes(scenes_dir)
    per: dict = {f: {d: {"t": [], "p": [], "s": []} for d in DISTANCES_M} for f in fills}
    skipped: dict[float, int] = {d: 0 for d in DISTANCES_M}
    scenes = tqdm(boxes, desc="scenes", unit="box", file=sys.stderr, disable=quiet)
    for smp in range_samples(scenes, DISTANCES_M, skipped):
        rgb = cv2.imdecode(np.frombuffer(smp.jpeg, dtype=np.uint8), cv2.IMREAD_COLOR_RGB)
        for f in fills:
            # the true box, scaled: oracle localisation
            label, sc = clf.predict(clf.crop(rgb, smp.box_px, context=context, fill=f))[0]  # type: ignore[arg-type]
            per[f][smp.distance_m]["t"].append(smp.scene.label)
            per[f][smp.distance_m]["p"].append(label)
            per[f][smp.distance_m]["s"].append(sc)
    res: dict = {"n_boxes": len(boxes), "skipped_upscale": skipped, "by_fill": {}}
    for f in fills:
        res["by_fill"][f] = {
            d: {"n": len(v["t"]), **{fl: rates(v["t"], v["p"], v["s"], fl) for fl in FLOORS}}
            for d, v in per[f].items() if v["t"]
        }
    return res


def bench_latency(clf: AppearanceClassifier, runs: int = 2000) -> dict:
    rng = np.random.default_rng(0)
    crops = rng.integers(0, 256, (64, clf.input_size, clf.input_size, 3), dtype=np.uint8)
    for i in range(50):
        clf.predict(crops[i % 64])
    times = []
    for i in range(runs):
        t = time.perf_counter()
        clf.predict(crops[i % 64])
        times.append((time.perf_counter() - t) * 1000)
    return {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99)), "runs": runs}


def floor_header() -> str:
    return "".join(f"{'acc@' + str(f):>9}{'far@' + str(f):>9}{'cmd@' + str(f):>9}" for f in FLOORS)


def floor_cells(row: dict) -> str:
    return "".join(f"{row[f][0]:>9.3f}{row[f][1]:>9.3f}{row[f][2]:>9.3f}" for f in FLOORS)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="shared data folder (default: SKYHAND_DATA, else ../shared/data)")
    p.add_argument("--model", type=Path, default=None, help="appearance ONNX (default: models/)")
    p.add_argument("--context", type=float, default=None, help="window context (default: the model card's)")
    p.add_argument("--floor", type=float, default=0.8, help="confidence floor for the summary line's *_floor keys")
    p.add_argument("--fills", default="replicate,image", help="scenes crop fills to measure (first = headline)")
    p.add_argument("--skip-photos", action="store_true")
    p.add_argument("--json", type=Path, default=None, help="write all figures here")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.floor not in FLOORS:
        p.error(f"--floor must be one of {FLOORS}")
    fills = [f for f in args.fills.split(",") if f]
    if not fills or any(f not in ("replicate", "image") for f in fills):
        p.error("--fills takes replicate and/or image")
    data = resolve_data_dir(args.data)
    try:
        clf = AppearanceClassifier(args.model)
    except ModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    context = args.context
    if context is None:
        card = clf.model_path.with_name("appearance_model_card.json")
        context = json.loads(card.read_text())["input"]["context"] if card.is_file() else CONTEXT
    print(f"model {clf.model_path.name} {clf.model_hash}  input {clf.input_size}px  context {context}  "
          f"size {clf.model_path.stat().st_size} bytes")
    print("acc = accuracy (other counts right when no command), far = false-action rate, cmd = commands read right; "
          "@F = predictions under confidence F count as other")
    summary: dict[str, object] = {}
    report: dict = {"model_hash": clf.model_hash, "context": context}
    try:
        if not args.skip_photos:
            ph = bench_photos(clf, data / "photos", Path(models_dir()) / TRAIN_PHOTOS_FILE, context, args.quiet)
            report["photos"] = ph
            print(f"\na) held-out photos (n={ph['n']}), range crops by hand box height")
            print(f"{'hand_px':>8}" + floor_header())
            for h, row in ph["by_height"].items():
                print(f"{h:>8}" + floor_cells(row))
                summary[f"photos_acc@{h}px"] = round(row[0.0][0], 4)
                summary[f"photos_far@{h}px"] = round(row[0.0][1], 4)
        sc = bench_scenes(clf, data / "scenes", context, fills, args.quiet)
    except ds.DataError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report["scenes"] = sc
    for i, f in enumerate(fills):
        print(f"\nb) scenes range protocol, oracle (true) box, fill={f} ({sc['n_boxes']} hands)")
        print(f"{'dist':>6}{'n':>5}" + floor_header())
        for d, row in sc["by_fill"][f].items():
            print(f"{str(d) + ' m':>6}{row['n']:>5}" + floor_cells(row))
            if i == 0:
                summary[f"acc@{d}m"] = round(row[0.0][0], 4)
                summary[f"far@{d}m"] = round(row[0.0][1], 4)
                summary[f"acc@{d}m_floor{args.floor}"] = round(row[args.floor][0], 4)
                summary[f"far@{d}m_floor{args.floor}"] = round(row[args.floor][1], 4)
                summary[f"cmd@{d}m_floor{args.floor}"] = round(row[args.floor][2], 4)
    lat = bench_latency(clf)
    report["latency"] = lat
    print(f"\nc) inference per crop, one thread: p50 {lat['p50_ms']:.3f} ms  p99 {lat['p99_ms']:.3f} ms "
          f"({lat['runs']} single-crop calls)")
    summary["infer_p50_ms"] = round(lat["p50_ms"], 3)
    summary["infer_p99_ms"] = round(lat["p99_ms"], 3)
    summary["model_kb"] = round(clf.model_path.stat().st_size / 1024, 1)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2, default=str) + "\n", encoding="utf-8")
    print(" ".join(f"{k}={v}" for k, v in summary.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
