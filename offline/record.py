"""``skyhand record``: store landmark samples of your own gestures, to train on them with the base data.

Sources: a camera (its index, e.g. ``0``), a video file, or a folder of images (a tight hand crop is padded the
way ``skyhand eval photos`` pads one). Each hand found becomes one row of ``OUT/landmarks.csv`` in the
landmarks_kz42 layout of the shared data (see docs/dataset.md), so ``skyhand train --extra OUT/landmarks.csv``
and ``skyhand eval landmarks OUT/landmarks.csv`` read it as they read the base data.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import cv2
import numpy as np
from tqdm import tqdm

from offline import dataset as ds
from services.vision_worker.features import kz42_features

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".webp"}
HEADER = ["source", "group", "label_raw", "target", "mirrored_frame",
          *[f"{axis}{i}" for i in range(21) for axis in "xy"]]
_LABEL = re.compile(r"^[a-z][a-z0-9_]{0,39}$")

if TYPE_CHECKING:
    from services.vision_worker.pipeline import Recognition


class FrameRecogniser(Protocol):
    """What recording needs of a pipeline (HandPipeline, or a stand-in in tests)."""

    def process_bgr(self, img: np.ndarray) -> Recognition: ...


class RecordError(ValueError):
    pass


def frames_from(source: str, every: int) -> Iterator[tuple[str, np.ndarray, bool]]:
    """(name, BGR image, is_tight_crop) for every ``every``-th frame or image of ``source``.

    Raises RecordError here, not at the first frame, if the source cannot be read: a typo must fail before the
    landmark model loads and before anything is written.
    """
    path = Path(source)
    if path.is_dir():
        files = sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise RecordError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in {path}")
        return _images(files[::every])
    if source.isdigit():
        quiet = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # our error below says it better
        try:
            capture = cv2.VideoCapture(int(source))
        finally:
            cv2.utils.logging.setLogLevel(quiet)
        if not capture.isOpened():
            raise RecordError(f"cannot open camera {source}: no such camera, or another program holds it "
                              "(give another index, a video file or a folder of images)")
        return _video(capture, f"camera{source}", every)
    if path.is_file():
        capture = cv2.VideoCapture(str(path))
        if not capture.isOpened():
            raise RecordError(f"cannot read video {path}")
        return _video(capture, path.name, every)
    raise RecordError(f"source {source!r} is not a camera index, a video file or a folder")


def _images(files: list[Path]) -> Iterator[tuple[str, np.ndarray, bool]]:
    for f in files:
        image = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if image is not None:
            yield f.name, image, min(image.shape[:2]) < 320


def _video(capture: cv2.VideoCapture, name: str, every: int) -> Iterator[tuple[str, np.ndarray, bool]]:
    try:
        index = 0
        while True:
            ok, frame = capture.read()
            if not ok:
                return
            if index % every == 0:
                yield f"{name}#{index}", frame, False
            index += 1
    finally:
        capture.release()


def landmark_row(points_px: np.ndarray, label: str, person: str, source: str, mirrored: bool) -> list[str]:
    # Stored in the source's own convention (no flip), with mirrored_frame saying which it is, as the base data.
    values = kz42_features(points_px, mirrored=True)
    return [source, person, label, label, "1" if mirrored else "0", *(f"{v:.4f}" for v in values)]


def record(label: str, source: str, out: Path, person: str = "me", mirrored: bool = False, every: int = 1,
           max_samples: int = 500, save_frames: bool = False, pipeline: FrameRecogniser | None = None) -> dict:
    if not _LABEL.match(label):
        raise RecordError(f"label {label!r}: use lower-case letters, digits and '_', starting with a letter")
    frames = frames_from(source, every)
    if pipeline is None:
        from services.vision_worker.pipeline import HandPipeline

        with HandPipeline.composed(num_hands=1, roi_tracking=not Path(source).is_dir()) as own:
            return _record(frames, label, out, person, mirrored, max_samples, save_frames, own)
    return _record(frames, label, out, person, mirrored, max_samples, save_frames, pipeline)


def _record(frames: Iterator[tuple[str, np.ndarray, bool]], label: str, out: Path, person: str, mirrored: bool,
            max_samples: int, save_frames: bool, pipeline: FrameRecogniser) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "landmarks.csv"
    new_file = not csv_path.is_file()
    frames_dir = out / "frames" / label
    if save_frames:
        frames_dir.mkdir(parents=True, exist_ok=True)
    seen = written = 0
    with csv_path.open("a", newline="") as f:
        writer = csv.writer(f)
        if new_file:
            writer.writerow(HEADER)
        bar = tqdm(frames, desc=f"recording {label}", unit="frame", file=sys.stderr)
        for name, image, tight in bar:
            seen += 1
            # A tight crop is prepared for the detector as `eval photos` does; a whole frame is read as it is.
            attempts: Sequence[tuple[int, float] | None] = ds.PREP_CASCADE if tight else (None,)
            hand_image = image
            for attempt in attempts:
                hand_image = image if attempt is None else ds.prepare_crop(image, *attempt)
                result = pipeline.process_bgr(hand_image)
                if result.hands:
                    break
            if not result.hands:
                continue
            h, w = hand_image.shape[:2]
            points = np.asarray(result.hands[0].landmarks, dtype=np.float64)[:, :2] * (w, h)
            writer.writerow(landmark_row(points, label, person, f"skyhand-record:{name}", mirrored))
            if save_frames:
                cv2.imwrite(str(frames_dir / f"{written:05d}.jpg"), hand_image)
            written += 1
            bar.set_postfix(samples=written)
            if written >= max_samples:
                break
    return {"label": label, "frames": seen, "samples": written, "csv": str(csv_path),
            "frames_dir": str(frames_dir) if save_frames else None}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="skyhand record", description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--label", required=True, help="the gesture's name, e.g. open_palm or my_wave")
    ap.add_argument("--source", required=True, help="camera index (0), video file, or folder of images")
    ap.add_argument("--out", type=Path, default=Path("recordings"), help="dataset folder (default recordings/)")
    ap.add_argument("--person", default="me", help="who is recording: the group for person-disjoint splits")
    ap.add_argument("--mirrored", action="store_true", help="the source is a mirrored (selfie) view")
    ap.add_argument("--every", type=int, default=1, help="use every N-th frame")
    ap.add_argument("--max", type=int, default=500, dest="max_samples", help="stop after this many samples")
    ap.add_argument("--save-frames", action="store_true", help="also keep the frames the samples came from")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        summary = record(args.label, args.source, args.out, args.person, args.mirrored, max(1, args.every),
                         args.max_samples, args.save_frames)
    except (RecordError, FileNotFoundError) as exc:
        print(f"skyhand record: error: {exc}", file=sys.stderr)
        return 2
    print(f"{summary['samples']} samples of {summary['label']!r} from {summary['frames']} frames -> {summary['csv']}")
    if summary["samples"] == 0:
        print("no hand was found: check the light, the distance (hand at least ~100 px tall) and the source",
              file=sys.stderr)
        return 1
    print(f"train with them: skyhand train --extra {summary['csv']}")
    print(f"samples={summary['samples']} frames={summary['frames']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
