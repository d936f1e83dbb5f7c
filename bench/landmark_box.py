#!/usr/bin/env python3
"""How much larger a photo's hand box is than the box of MediaPipe's landmarks on the same hand.

The appearance classifier was trained on photo boxes (drawn around the whole hand); at run time it reads the box of
the landmarks, which runs through the finger tips' centres and the knuckles. The pipeline grows the landmark box by
the median ratios measured here (services/vision_worker/pipeline.py, LANDMARK_BOX_GROWTH) before it crops.

Measured on TRAINING photos only (ids in models/gesture_train_photos.txt), so the held-out photos that score the
pipeline play no part in the choice: each photo is prepared as `skyhand eval photos` does (dataset.PREP_CASCADE), the
whole-frame pipeline finds the hand, and the photo's own box (the whole crop, scaled as prepared) is compared with
the landmark box, width to width and height to height.

Usage: .venv/bin/python bench/landmark_box.py [--data DIR] [--limit 1500] [--seed 0]
The last line printed is key=value pairs.
"""

from __future__ import annotations

import argparse
import sys

import cv2
import numpy as np
from tqdm import tqdm

from offline import dataset as ds
from offline.dataset import resolve_data_dir
from offline.evaluate import open_pipeline, training_photo_hashes


def ratios(data_dir: str | None, limit: int, seed: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(width ratios, height ratios, photos tried) of photo box to landmark box, for up to `limit` photos."""
    pipeline = open_pipeline(None, None, num_hands=1)
    trained = training_photo_hashes(pipeline.classifier.model_path)
    if not trained:
        sys.exit("the model has no list of training photos (models/gesture_train_photos.txt): run `skyhand train`")
    photos = ds.list_photos(resolve_data_dir(data_dir) / "photos")
    np.random.default_rng(seed).shuffle(photos)
    widths: list[float] = []
    heights: list[float] = []
    tried = 0
    with pipeline, tqdm(total=limit, desc="training photos", unit="photo", file=sys.stderr) as bar:
        for photo in photos:
            if len(widths) >= limit:
                break
            data = photo.path.read_bytes()
            if ds.content_hash(data)[:12] not in trained:
                continue
            tried += 1
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                continue
            for hand_px, pad in ds.PREP_CASCADE:
                found = pipeline.process_bgr(ds.prepare_crop(img, hand_px, pad)).hands
                if found:
                    break
            else:
                continue
            h, w = img.shape[:2]
            scale = hand_px / max(h, w)  # prepare_crop's scale: the photo's box in the prepared image
            _, _, bw, bh = found[0].box_px
            widths.append(w * scale / bw)
            heights.append(h * scale / bh)
            bar.update(1)
    return np.array(widths), np.array(heights), tried


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", help="the shared data folder (default $SKYHAND_DATA)")
    ap.add_argument("--limit", type=int, default=1500, help="photos with a hand found to measure (default 1500)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    widths, heights, tried = ratios(args.data, args.limit, args.seed)
    if len(widths) == 0:
        sys.exit("no hand found in any training photo")
    print(f"photo box / landmark box on {len(widths)} training photos with a hand found (of {tried} tried)\n")
    print("| side | p25 | median | p75 |")
    print("|---|---|---|---|")
    for name, values in (("width", widths), ("height", heights)):
        p25, p50, p75 = np.percentile(values, [25, 50, 75])
        print(f"| {name} | {p25:.3f} | {p50:.3f} | {p75:.3f} |")
    print(f"\nwidth_ratio_median={np.median(widths):.3f} height_ratio_median={np.median(heights):.3f} "
          f"n={len(widths)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
