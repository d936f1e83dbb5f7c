#!/usr/bin/env python3
"""JPEG encode and decode of a 720p frame: at full size, and at half and quarter size by libjpeg's scaled decode
(``cv2.IMREAD_REDUCED_COLOR_2`` / ``_4``, which skips most of the inverse DCT), the size the palm detector's search
needs (its input is 192 px; a 1280×720 frame is already reduced for it).

Frames: the shared scenes (data/scenes/images, people photographed at a distance) scaled and cropped to
1280×720, each encoded at --quality as the drone agent does, then encoded and decoded --repeat times each.
Prints p50/p95 per operation and the last line as key=value.

Usage: .venv/bin/python bench/jpeg_decode.py [--frames 40] [--repeat 5] [--quality 80]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from shared.config import data_dir

W, H = 1280, 720
DECODES = {"full": cv2.IMREAD_COLOR, "half": cv2.IMREAD_REDUCED_COLOR_2, "quarter": cv2.IMREAD_REDUCED_COLOR_4}


def frames(count: int) -> list[np.ndarray]:
    root = data_dir()
    images = sorted((root / "scenes" / "images").glob("*.jpg"))[:count] if root else []
    if not images:
        raise SystemExit("no scenes under data/scenes/images (set $SKYHAND_DATA; docs/dataset.md)")
    out = []
    for path in images:
        img = cv2.imread(str(path))
        if img is None:
            continue
        scale = max(W / img.shape[1], H / img.shape[0])
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        y0, x0 = (img.shape[0] - H) // 2, (img.shape[1] - W) // 2
        out.append(np.ascontiguousarray(img[y0:y0 + H, x0:x0 + W]))
    return out


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q / 100 * len(ordered)))]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--quality", type=int, default=80)
    args = p.parse_args()
    cv2.setNumThreads(1)
    params = [int(cv2.IMWRITE_JPEG_QUALITY), args.quality]
    shots = frames(args.frames)
    ms: dict[str, list[float]] = {"encode": [], **{name: [] for name in DECODES}}
    sizes = []
    for img in shots:
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            ok, buf = cv2.imencode(".jpg", img, params)
            ms["encode"].append(1000 * (time.perf_counter() - t0))
            assert ok
        sizes.append(buf.size)
        for name, flag in DECODES.items():
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                out = cv2.imdecode(buf, flag)
                ms[name].append(1000 * (time.perf_counter() - t0))
            assert out is not None and out.shape[1] in (W, W // 2, W // 4)
    print(f"{len(shots)} frames of {W}×{H}, JPEG quality {args.quality}, {statistics.mean(sizes) / 1000:.0f} kB "
          f"on average, one thread")
    print(f"{'operation':<16} {'p50 ms':>7} {'p95 ms':>7}")
    for name, values in ms.items():
        label = name if name == "encode" else f"decode {name}"
        print(f"{label:<16} {pct(values, 50):>7.2f} {pct(values, 95):>7.2f}")
    both = {name: pct(ms["encode"], 50) + pct(ms[name], 50) for name in DECODES}
    for name, total in both.items():
        print(f"encode + decode {name}: {total:.2f} ms p50")
    pairs = [f"encode_p50_ms={pct(ms['encode'], 50):.2f}",
             *(f"decode_{name}_p50_ms={pct(ms[name], 50):.2f}" for name in DECODES),
             *(f"encode_decode_{name}_p50_ms={total:.2f}" for name, total in both.items())]
    print(" ".join(pairs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
