#!/usr/bin/env python3
"""What a pose pass costs in MediaPipe's IMAGE mode (what person-first search runs now) and in VIDEO mode.

In IMAGE mode the pose landmarker runs its person detector on every call; in VIDEO mode it takes the body's region
from the last call's landmarks and runs the detector only when it holds no body. For every k-th labelled scene hand,
the frame is scaled and placed as `skyhand eval range` does at `--distance` (without its JPEG round trip), a window
of `--window` px is cut around the hand (about where person-first search looks once it has found the operator) and
both landmarkers read it `--calls` times in a row, on one core. The VIDEO-mode landmarker is made afresh for each
scene (not timed), its clock 33 ms a call: its first call runs the detector, the later ones follow the body it
found, as a follower of an operator whose window stays put would.

Usage: .venv/bin/python bench/pose_modes.py [--data DIR] [--every 10] [--calls 5] [--distance 5] [--window 400]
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
from mediapipe import Image, ImageFormat
from mediapipe.tasks.python.core.base_options import BaseOptions
from mediapipe.tasks.python.vision import PoseLandmarker, PoseLandmarkerOptions, RunningMode

from offline import dataset as ds
from offline.evaluate import MAX_UPSCALE, range_frame, range_scale
from services.vision_worker.native_log import quiet_notices
from services.vision_worker.person import POSE_TASK_FILE
from shared.config import data_dir, models_dir


def landmarker(task: Path, mode: RunningMode) -> PoseLandmarker:
    # The confidences person.PoseLocator uses.
    with quiet_notices():
        return PoseLandmarker.create_from_options(PoseLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(task)), running_mode=mode, num_poses=1,
            min_pose_detection_confidence=0.3, min_pose_presence_confidence=0.3))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="shared data folder (default: $SKYHAND_DATA)")
    parser.add_argument("--every", type=int, default=10, help="use every k-th labelled scene hand")
    parser.add_argument("--calls", type=int, default=5, help="calls per window and mode")
    parser.add_argument("--distance", type=float, default=5.0, help="metres (range protocol)")
    parser.add_argument("--window", type=int, default=400, help="side of the window around the hand, px")
    args = parser.parse_args(argv)
    root = args.data if args.data is not None else data_dir()
    scenes = root / "scenes" if root is not None else None
    if scenes is None or not (scenes / "boxes.csv").is_file():
        print("error: scenes not found: set SKYHAND_DATA to the shared data folder", file=sys.stderr)
        return 2
    task = Path(models_dir()) / POSE_TASK_FILE
    if not task.is_file():
        print(f"error: {task} missing: run `make models`", file=sys.stderr)
        return 2
    if args.every < 1 or args.calls < 1 or args.window < 32:
        parser.error("--every and --calls must be at least 1, --window at least 32")
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    modes = {"image": landmarker(task, RunningMode.IMAGE), "video": landmarker(task, RunningMode.VIDEO)}
    times: dict[str, list[float]] = {m: [] for m in modes}
    found = dict.fromkeys(modes, 0)
    video_later: list[float] = []  # VIDEO-mode calls after the first on a window
    half = args.window // 2
    try:
        for sb in ds.read_scenes(scenes)[:: args.every]:
            with quiet_notices():
                modes["video"].close()
            modes["video"] = landmarker(task, RunningMode.VIDEO)
            clock_ms = 0
            image = cv2.imread(str(sb.image))
            scale = range_scale(sb.box[3], sb.hagrid_class, args.distance)
            if image is None or scale > MAX_UPSCALE:
                continue
            frame, (cx, cy) = range_frame(image, sb.box, scale)
            x0, y0 = int(max(0.0, cx - half)), int(max(0.0, cy - half))
            crop = cv2.cvtColor(frame[y0 : y0 + args.window, x0 : x0 + args.window], cv2.COLOR_BGR2RGB)
            mp_image = Image(image_format=ImageFormat.SRGB, data=np.ascontiguousarray(crop))
            for call in range(args.calls):
                for mode, lm in modes.items():
                    t0 = time.perf_counter()
                    if mode == "video":
                        clock_ms += 33
                        result = lm.detect_for_video(mp_image, clock_ms)
                    else:
                        result = lm.detect(mp_image)
                    ms = (time.perf_counter() - t0) * 1000.0
                    times[mode].append(ms)
                    found[mode] += bool(result.pose_landmarks)
                    if mode == "video" and call > 0:
                        video_later.append(ms)
    finally:
        with quiet_notices():
            for lm in modes.values():
                lm.close()

    n = len(times["image"])
    print(f"pose pass on {args.window} px windows around range-protocol hands at {args.distance:g} m: "
          f"{n // args.calls} scenes, {args.calls} calls each, one core")
    print("| mode | calls | p50 ms | p99 ms | a body found |")
    print("|---|---|---|---|---|")
    for mode, t in times.items():
        print(f"| {mode} | {len(t)} | {np.percentile(t, 50):.2f} | {np.percentile(t, 99):.2f} | {found[mode]} |")
    if video_later:
        later = np.asarray(video_later)
        print(f"| video, after the first call on a window | {len(later)} | {np.percentile(later, 50):.2f} | "
              f"{np.percentile(later, 99):.2f} | |")
    keys = " ".join(f"pose_{mode}_p{q}_ms={np.percentile(t, q):.2f}" for mode, t in times.items() for q in (50, 99))
    print(f"{keys} calls={n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
