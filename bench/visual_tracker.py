#!/usr/bin/env python3
"""What one update of the visual tracker (services/vision_worker/visual_track.py) costs on range-protocol frames.

The long-range-appearance pipeline hands a small hand that the palm detector lost to a CSRT tracker, and on the
tracker's turns the update is most of the frame. For every k-th labelled scene hand and each distance, the frame is
scaled and placed as `skyhand eval range` does (evaluate.range_scale / range_frame, without its JPEG round trip),
the tracker is started on the scaled labelled box, then updated on `--updates` frames shifted by a pixel each (the
hand moving a little). Timed: the update call alone, on one core.

Usage: .venv/bin/python bench/visual_tracker.py [--data DIR] [--every 6] [--updates 6] [--distances 3,5,8,10]
The last line printed is key=value pairs (units in the keys).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from offline import dataset as ds
from offline.evaluate import MAX_UPSCALE, range_frame, range_scale
from services.vision_worker import roi
from services.vision_worker.visual_track import VisualTracker
from shared.config import data_dir


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="shared data folder (default: $SKYHAND_DATA)")
    parser.add_argument("--every", type=int, default=6, help="use every k-th labelled scene hand")
    parser.add_argument("--updates", type=int, default=6, help="timed updates per started track")
    parser.add_argument("--distances", default="3,5,8,10", help="metres")
    args = parser.parse_args(argv)
    root = args.data if args.data is not None else data_dir()
    scenes = root / "scenes" if root is not None else None
    if scenes is None or not (scenes / "boxes.csv").is_file():
        print("error: scenes not found: set SKYHAND_DATA to the shared data folder", file=sys.stderr)
        return 2
    if args.every < 1 or args.updates < 1:
        parser.error("--every and --updates must be at least 1")
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    distances = [float(v) for v in args.distances.split(",")]
    boxes = ds.read_scenes(scenes)[:: args.every]
    times: dict[float, list[float]] = {d: [] for d in distances}
    for n, sb in enumerate(boxes, 1):
        image = cv2.imread(str(sb.image))
        if image is None:
            continue
        for d in distances:
            scale = range_scale(sb.box[3], sb.hagrid_class, d)
            if scale > MAX_UPSCALE:
                continue
            frame, (cx, cy) = range_frame(image, sb.box, scale)
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            w, h = sb.box[2] * scale, sb.box[3] * scale
            tracker = VisualTracker()
            tracker.start(rgb, roi.Box(cx - w / 2.0, cy - h / 2.0, w, h))
            for k in range(1, args.updates + 1):
                shifted = np.roll(rgb, k, axis=1)
                t0 = time.perf_counter()
                tracker.update(shifted)
                times[d].append((time.perf_counter() - t0) * 1000.0)
        if n % 10 == 0:
            print(f"  {n}/{len(boxes)} hands", file=sys.stderr, flush=True)

    print(f"visual tracker update on range-protocol frames: {len(boxes)} scene hands, {args.updates} updates each, "
          "one core")
    print("| distance | updates | p50 ms | p99 ms |")
    print("|---|---|---|---|")
    for d, t in times.items():
        if t:
            print(f"| {d:g} m | {len(t)} | {np.percentile(t, 50):.2f} | {np.percentile(t, 99):.2f} |")
    every = np.concatenate([np.asarray(t) for t in times.values() if t]) if any(times.values()) else np.zeros(1)
    print(f"tracker_update_p50_ms={np.percentile(every, 50):.2f} tracker_update_p99_ms={np.percentile(every, 99):.2f} "
          f"updates={sum(len(t) for t in times.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
