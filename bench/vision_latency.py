#!/usr/bin/env python3
"""Per-frame vision latency on 1280×720 JPEG frames, for each recognition pipeline (whole-frame, tracking, long-range).

Frames are composed from the shared hand photos (photos/<class>/*.jpg): each crop is padded with its own edge
pixels (a tight crop pasted bare gives the palm detector no wrist or background to go on, and it then misses
most fists), scaled so the hand is about --hand-px tall and pasted on a plain grey 1280×720 background at a few
positions; one frame in --no-hand-every has no hand. Frames come in short "clips" (the same hand held at one
place for --clip frames), as a camera would deliver them, so ROI tracking has something to track.

A second stream, "scenes", shows whole people: the shared scenes rescaled by the range protocol to the distances
of --distances (clips of --clip frames each), the case the long-range pipeline is for (pose passes, small hands).
--one-core pins the process to one CPU, as the long-range budget (p50 ≤ 25 ms, p99 ≤ 50 ms) is stated for one core.

Usage: .venv/bin/python bench/vision_latency.py [--frames N] [--one-core]
The last line printed is key=value pairs for machines to read.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from offline import dataset as ds
from offline.evaluate import MAX_UPSCALE, range_frame, range_scale
from services.vision_worker.classifier import GestureClassifier
from services.vision_worker.pipeline import HandPipeline
from services.vision_worker.pipeline_config import PIPELINES
from shared.config import data_dir, models_dir
from shared.vocabulary import NO_HAND

FRAME_W, FRAME_H = 1280, 720
CLASSES = ("palm", "fist", "like", "peace", "one")
# Centres of the pasted hand: middle, the four quadrants, near an edge.
POSITIONS = ((640, 360), (320, 200), (960, 200), (320, 520), (960, 520), (1180, 360))
BACKGROUND = (118, 122, 126)
STAGES = ("decode", "landmarks", "classify", "total")


@dataclass(frozen=True)
class Shot:
    jpeg: bytes
    label: str  # photo class, or NO_HAND


def pad_and_scale(photo: np.ndarray, hand_px: int) -> np.ndarray:
    scale = hand_px / photo.shape[0]
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
    img = cv2.resize(photo, None, fx=scale, fy=scale, interpolation=interp)
    border = int(0.3 * hand_px)
    return cv2.copyMakeBorder(img, border, border, border, border, cv2.BORDER_REPLICATE)


def compose(patch: np.ndarray | None, centre: tuple[int, int]) -> np.ndarray:
    frame = np.full((FRAME_H, FRAME_W, 3), BACKGROUND, dtype=np.uint8)
    if patch is None:
        return frame
    h, w = patch.shape[:2]
    x0 = min(max(centre[0] - w // 2, 0), FRAME_W - w)
    y0 = min(max(centre[1] - h // 2, 0), FRAME_H - h)
    frame[y0 : y0 + h, x0 : x0 + w] = patch
    return frame


def encode(frame: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def pick_frames(
    photos: Path, pipe: HandPipeline, per_class: int, hand_px: int, quality: int
) -> tuple[list[tuple[str, bytes]], str]:
    """Composed hand frames (class, JPEG) that the whole-frame detector finds, from the sharpest photos.

    Sharpest = largest crops, so the least upscaling. At ~140 px a pasted crop is found only some of the time,
    and which (photo, position) pairs work is close to chance; keeping only found frames makes the timed set
    hand frames as in flight (a hand-free frame costs about half as much and would flatter the figures). The
    screening counts are printed so the selection is visible.
    """
    kept: list[tuple[str, bytes]] = []
    notes = []
    for cls in CLASSES:
        files = sorted((photos / cls).glob("*.jpg"))
        read = [(f, cv2.imread(str(f))) for f in files]
        imgs = [(f, im) for f, im in read if im is not None]
        imgs.sort(key=lambda t: (-t[1].shape[0] * t[1].shape[1], t[0].name))
        used = tried = found = 0
        for _f, im in imgs[: per_class * 4]:
            patch = pad_and_scale(im, hand_px)
            hits = 0
            for pos in POSITIONS:
                jpeg = encode(compose(patch, pos), quality)
                pipe.reset()
                tried += 1
                if pipe.process_jpeg(jpeg).hands:
                    hits += 1
                    kept.append((cls, jpeg))
            found += hits
            used += hits > 0
            if used == per_class:
                break
        notes.append(f"{cls} {found}/{tried}")
    # Round-robin over classes, so consecutive clips show different gestures.
    by_class = {c: [j for k, j in kept if k == c] for c in CLASSES}
    mixed = [
        (c, by_class[c][i])
        for i in range(max(map(len, by_class.values()), default=0))
        for c in CLASSES
        if i < len(by_class[c])
    ]
    return mixed, ", ".join(notes)


def build_shots(frames: list[tuple[str, bytes]], n: int, clip: int, no_hand_every: int, quality: int) -> list[Shot]:
    shots: list[Shot] = []
    no_hand = encode(compose(None, POSITIONS[0]), quality)
    k = 0
    while len(shots) < n:
        cls, jpeg = frames[k % len(frames)]
        for _ in range(clip):
            if len(shots) >= n:
                break
            # Interleaved hand-free frames also exercise the ROI's fall-back to the whole frame.
            if no_hand_every and len(shots) % no_hand_every == no_hand_every - 1:
                shots.append(Shot(no_hand, NO_HAND))
            else:
                shots.append(Shot(jpeg, cls))
        k += 1
    return shots


def scene_shots(scenes: Path, n: int, clip: int, distances: list[float], quality: int) -> list[Shot]:
    """Clips of whole people at range: each scene at each distance, held for `clip` frames."""
    shots: list[Shot] = []
    boxes = ds.read_scenes(scenes)
    k = 0
    while len(shots) < n and boxes:
        sb = boxes[(k // len(distances)) % len(boxes)]
        d = distances[k % len(distances)]
        k += 1
        image = cv2.imread(str(sb.image))
        scale = range_scale(sb.box[3], sb.hagrid_class, d)
        if image is None or scale > MAX_UPSCALE:
            continue
        jpeg = encode(range_frame(image, sb.box, scale)[0], quality)
        shots += [Shot(jpeg, sb.hagrid_class)] * min(clip, n - len(shots))
    return shots


def run(pipe: HandPipeline, shots: list[Shot], warmup: int) -> dict[str, Any]:  # stage arrays and shares
    pipe.reset()
    for s in shots[:warmup]:
        pipe.process_jpeg(s.jpeg)
    pipe.reset()
    rows = []
    found = roi_used = 0
    followed_before = pipe.frames_followed
    for s in shots:
        t0 = time.perf_counter()
        r = pipe.process_jpeg(s.jpeg)
        total = (time.perf_counter() - t0) * 1000.0
        rows.append([r.timings_ms["decode"], r.timings_ms["landmarks"], r.timings_ms["classify"], total])
        found += bool(r.hands) and s.label != NO_HAND
        roi_used += r.roi_used
    arr = np.asarray(rows)
    hand_frames = sum(s.label != NO_HAND for s in shots)
    return {
        **{stage: arr[:, i] for i, stage in enumerate(STAGES)},
        "found_pct": 100.0 * found / max(1, hand_frames),
        "roi_pct": 100.0 * roi_used / len(shots),
        "followed_pct": 100.0 * (pipe.frames_followed - followed_before) / len(shots),
        "no_hand": np.array([s.label == NO_HAND for s in shots]),
    }


def pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=150, help="timed frames per mode (at least 100)")
    parser.add_argument("--warmup", type=int, default=15)
    parser.add_argument("--hand-px", type=int, default=140, help="hand height in the frame (140 px ≈ 1 m on a Tello)")
    parser.add_argument("--clip", type=int, default=10, help="consecutive frames of the same hand and place")
    parser.add_argument("--no-hand-every", type=int, default=10, help="every Nth frame has no hand (0: never)")
    parser.add_argument("--quality", type=int, default=80, help="JPEG quality of the frames")
    parser.add_argument("--per-class", type=int, default=4, help="photos per class")
    parser.add_argument("--distances", default="1,3,5,10", help="scene stream distances in metres")
    parser.add_argument("--one-core", action="store_true", help="pin the process to one CPU")
    args = parser.parse_args(argv)
    if args.frames < 100:
        parser.error("--frames must be at least 100 for a meaningful p99")

    data = data_dir()
    if data is None or not (data / "photos").is_dir():
        print("error: shared data not found: set SKYHAND_DATA (default ../shared/data)", file=sys.stderr)
        return 2
    task = Path(models_dir()) / "hand_landmarker.task"
    if not task.is_file():
        print(f"error: {task} missing: run `make models`", file=sys.stderr)
        return 2
    classifier = GestureClassifier()
    if args.one_core:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    distances = [float(v) for v in args.distances.split(",")]

    pipes = {name: HandPipeline.named(name, task, classifier) for name in PIPELINES}
    try:
        frames, screening = pick_frames(data / "photos", pipes["whole-frame"], args.per_class, args.hand_px,
                                        args.quality)
        if not frames:
            print("error: the detector found no hand in any composed frame", file=sys.stderr)
            return 1
        streams = {"photos": build_shots(frames, args.frames, args.clip, args.no_hand_every, args.quality),
                   "scenes": scene_shots(data / "scenes", args.frames, args.clip * 3, distances, args.quality)}
        results = {(src, name): run(pipe, shots, args.warmup)
                   for src, shots in streams.items() for name, pipe in pipes.items()}
    finally:
        for pipe in pipes.values():
            pipe.close()

    shots = streams["photos"]
    kb = np.mean([len(s.jpeg) for s in shots]) / 1000.0
    cpus = len(os.sched_getaffinity(0))
    print(
        f"vision latency: {len(shots)} frames per stream of {FRAME_W}×{FRAME_H}, JPEG q{args.quality} (~{kb:.0f} kB); "
        f"photos: hand ≈{args.hand_px} px, {len(frames)} distinct hand frames (found/screened: {screening}); "
        f"scenes: whole people at {args.distances} m; {cpus} CPU(s) used, model {classifier.model_hash}"
    )
    header = f"{'stream':<8}{'pipeline':<13}" + "".join(f"{s + ' p50':>15}{s + ' p99':>15}" for s in STAGES)
    print(header + f"{'hands found':>13}{'ROI used':>10}{'followed':>10}")
    for (src, mode), r in results.items():
        cells = "".join(f"{pct(r[s], 50):>12.2f} ms{pct(r[s], 99):>12.2f} ms" for s in STAGES)
        print(f"{src:<8}{mode:<13}{cells}{r['found_pct']:>12.0f}%{r['roi_pct']:>9.0f}%{r['followed_pct']:>9.0f}%")

    w, t = results[("photos", "whole-frame")], results[("photos", "tracking")]
    nh = w["no_hand"]
    if nh.any() and (~nh).any():
        hand_w, hand_t = pct(w["total"][~nh], 50), pct(t["total"][~nh], 50)
        none_w, none_t = pct(w["total"][nh], 50), pct(t["total"][nh], 50)
        print(
            f"total p50 by frame kind: hand frames {hand_w:.2f} ms (ROI {hand_t:.2f}), "
            f"no-hand frames {none_w:.2f} ms (ROI {none_t:.2f}: the crop, then the whole frame)"
        )
    lr, lr_scenes = results[("photos", "long-range")], results[("scenes", "long-range")]
    lra, lra_scenes = results[("photos", "long-range-appearance")], results[("scenes", "long-range-appearance")]
    kv = {
        "vision_p50_ms": pct(w["total"], 50),
        "vision_p99_ms": pct(w["total"], 99),
        "decode_p50_ms": pct(w["decode"], 50),
        "landmarks_p50_ms": pct(w["landmarks"], 50),
        "classify_p50_ms": pct(w["classify"], 50),
        "roi_vision_p50_ms": pct(t["total"], 50),
        "roi_vision_p99_ms": pct(t["total"], 99),
        "roi_landmarks_p50_ms": pct(t["landmarks"], 50),
        "lr_vision_p50_ms": pct(lr["total"], 50),
        "lr_vision_p99_ms": pct(lr["total"], 99),
        "lr_scenes_p50_ms": pct(lr_scenes["total"], 50),
        "lr_scenes_p99_ms": pct(lr_scenes["total"], 99),
        "lra_vision_p50_ms": pct(lra["total"], 50),
        "lra_vision_p99_ms": pct(lra["total"], 99),
        "lra_scenes_p50_ms": pct(lra_scenes["total"], 50),
        "lra_scenes_p99_ms": pct(lra_scenes["total"], 99),
        "hands_found_pct": w["found_pct"],
        "roi_hands_found_pct": t["found_pct"],
        "roi_used_pct": t["roi_pct"],
        "roi_followed_pct": t["followed_pct"],
    }
    print(
        " ".join(f"{k}={v:.2f}" if "pct" not in k else f"{k}={v:.0f}" for k, v in kv.items())
        + f" frames={len(shots)} cpus={cpus}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
