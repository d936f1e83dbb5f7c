"""MediaPipe's hand landmarker on one image (a frame, a crop of it, or its mirror image), points mapped to the frame."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from mediapipe import Image, ImageFormat
from mediapipe.tasks.python.core.base_options import BaseOptions
from mediapipe.tasks.python.vision import HandLandmarker, HandLandmarkerOptions, HandLandmarkerResult, RunningMode

from services.vision_worker import roi
from services.vision_worker.native_log import quiet_notices

TASK_FILE = "hand_landmarker.task"
_MIRRORED_HAND = {"Left": "Right", "Right": "Left"}

# Makes a landmarker for a running mode and a number of hands.
LandmarkerFactory = Callable[[RunningMode, int], HandLandmarker]


@dataclass(frozen=True, slots=True)
class Found:
    """One hand found: its landmarks in full-frame pixels (z scaled like x)."""

    points_px: np.ndarray  # (21, 3)
    handedness: str
    handedness_score: float
    has_depth: bool = True  # False: z is a placeholder (landmarks given without depth), not MediaPipe's estimate
    mirrored: bool = False  # found on the mirror image of the frame (points mapped back to the frame as taken)


def _make_landmarker(task: str, detection: float, presence: float, tracking: float, mode: RunningMode,
                     hands: int) -> HandLandmarker:
    with quiet_notices():
        return HandLandmarker.create_from_options(HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=task),
            running_mode=mode,
            num_hands=hands,
            min_hand_detection_confidence=detection,
            min_hand_presence_confidence=presence,
            min_tracking_confidence=tracking,
        ))


def landmarker_factory(task: Path, detection: float, presence: float, tracking: float) -> LandmarkerFactory:
    # A partial of a module function, with no reference to a pipeline: the followers keep this factory, and a cycle
    # through the pipeline would leave its landmarkers to the garbage collector, whose close() at an arbitrary moment
    # (in the middle of an import) can deadlock MediaPipe's dispatcher.
    return functools.partial(_make_landmarker, str(task), detection, presence, tracking)


def as_image(rgb: np.ndarray, mirrored: bool) -> Image:
    """The image handed to MediaPipe: `rgb` as taken or mirrored."""
    # cv2.flip: a numpy copy of the reversed view costs about 8 ms on a whole 720p frame, cv2.flip 0.2 ms.
    return Image(image_format=ImageFormat.SRGB, data=cv2.flip(rgb, 1) if mirrored else np.ascontiguousarray(rgb))


def hands_in(result: HandLandmarkerResult, image_size: tuple[int, int], window: roi.Window | None,
             mirrored: bool) -> list[Found]:
    """The hands of a landmarker's result on an image of `image_size` (width, height): the crop `window` of the frame
    (None: the whole frame), read as taken or mirrored."""
    frame_window = window if window is not None else roi.Window(0, 0, *image_size)
    out: list[Found] = []
    for i, marks in enumerate(result.hand_landmarks):
        norm = np.array([(m.x, m.y, m.z) for m in marks], dtype=np.float64)
        if mirrored:
            norm[:, 0] = 1.0 - norm[:, 0]
        pts = roi.crop_to_frame(norm, frame_window)
        cats = result.handedness[i] if i < len(result.handedness) else []
        label = cats[0].category_name if cats else "unknown"
        if mirrored:
            label = _MIRRORED_HAND.get(label, label)
        score = float(cats[0].score) if cats else 0.0
        out.append(Found(points_px=pts, handedness=label or "unknown", handedness_score=score, mirrored=mirrored))
    return out


class HandDetector:
    """The landmarker in IMAGE mode: every call independent, so a tile one frame and the whole frame the next is
    fine (the search, the person windows, a window read afresh)."""

    def __init__(self, landmarker: HandLandmarker) -> None:
        self.landmarker = landmarker

    def detect(self, rgb: np.ndarray, window: roi.Window | None, mirrored: bool) -> list[Found]:
        """The hands on `rgb` (the whole frame, or the crop `window` of it), points in frame pixels."""
        result = self.landmarker.detect(as_image(rgb, mirrored))
        return hands_in(result, (rgb.shape[1], rgb.shape[0]), window, mirrored)

    def close(self) -> None:
        with quiet_notices():
            self.landmarker.close()
