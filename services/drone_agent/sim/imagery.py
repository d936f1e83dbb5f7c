"""What the simulated operator's hand looks like: real HaGRID photos, or landmark templates without data.

Gestures map to the HaGRID class folders of ``$SKYHAND_DATA/photos/`` as the data README's evaluation
mapping does. HaGRID has no sideways pointing, so ``point_left_user`` / ``point_right_user`` are the
``one`` photos (index finger up) turned by 90°. The operator faces the camera, and this camera image is
NOT mirrored (it is what the drone sees, not a selfie view): the operator's own left is image RIGHT. So
pointing to the operator's left (``point_left_user``) is ``one`` turned clockwise, finger to image right;
``point_right_user`` is turned counter-clockwise, finger to image left.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from shared.config import data_path
from shared.vocabulary import GESTURES, POINT_LEFT, POINT_RIGHT, hagrid_classes

# The HaGRID photo classes each gesture is shown with (shared/vocabulary.py holds the mapping).
PHOTO_CLASSES: dict[str, tuple[str, ...]] = {g: hagrid_classes(g) for g in GESTURES}

# cv2.rotate codes; see the module docstring for why left is clockwise.
PHOTO_ROTATION: dict[str, int] = {
    POINT_LEFT: cv2.ROTATE_90_CLOCKWISE,
    POINT_RIGHT: cv2.ROTATE_90_COUNTERCLOCKWISE,
}

# Real height of the hand box (the data README's range protocol): a fist is about 10 cm tall, an open
# hand about 19 cm from wrist to finger tips.
FIST_BOX_M = 0.10
HAND_BOX_M = 0.19

ImageryMode = Literal["photos", "landmark-templates"]

DEFAULT_TEMPLATES = Path(__file__).resolve().parents[3] / "models" / "gesture_templates.json"

# MediaPipe's 21-landmark hand skeleton.
HAND_CONNECTIONS: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 4), (0, 5), (5, 6), (6, 7), (7, 8), (5, 9), (9, 10), (10, 11), (11, 12),
    (9, 13), (13, 14), (14, 15), (15, 16), (13, 17), (17, 18), (18, 19), (19, 20), (0, 17),
)


def hand_box_m(gesture: str) -> float:
    """Real length of the hand box along the hand (wrist to tips) for ``gesture``."""
    return FIST_BOX_M if gesture == "fist" else HAND_BOX_M


def default_data_dir() -> Path:
    """``$SKYHAND_DATA``, else ``../shared/data`` beside the project (see shared.config)."""
    return data_path()


class Display(BaseModel):
    """What the operator shows at one moment: a gesture (None: no hand up) held at ``hand_m`` (world).

    ``show_id`` changes whenever the operator starts a new showing (another gesture, or the same one
    shown again); the camera then picks another photo and keeps it for the whole showing.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    gesture: str | None = None
    show_id: int = 0
    # Beside the head of a 1.75 m person, right hand (the operator's right is -y), a little forward.
    hand_m: tuple[float, float, float] = (0.15, -0.25, 1.5)
    step_index: int | None = None


def photos_available(data_dir: Path | None) -> bool:
    """True when every photo class that a gesture needs has at least one jpg."""
    if data_dir is None:
        return False
    root = Path(data_dir) / "photos"
    needed = {c for classes in PHOTO_CLASSES.values() for c in classes}
    return all(any((root / c).glob("*.jpg")) for c in needed) if root.is_dir() else False


def resolve_imagery(data_dir: Path | None, imagery: str) -> ImageryMode:
    """``auto`` picks photos when the data folder has them; an explicit ``photos`` insists on them."""
    if imagery == "auto":
        return "photos" if photos_available(data_dir) else "landmark-templates"
    if imagery == "photos":
        if not photos_available(data_dir):
            raise FileNotFoundError(
                f"imagery='photos' but {data_dir}/photos lacks one of the HaGRID class folders "
                f"{sorted({c for cs in PHOTO_CLASSES.values() for c in cs})}; set SKYHAND_DATA or use "
                "imagery='landmark-templates'")
        return "photos"
    if imagery == "landmark-templates":
        return "landmark-templates"
    raise ValueError(f"imagery must be 'auto', 'photos' or 'landmark-templates', not {imagery!r}")


class PhotoLibrary:
    """Picks and loads hand photos per gesture. Deterministic for a given seed and call order."""

    def __init__(self, data_dir: Path, seed: int = 0, cache_size: int = 64) -> None:
        self.root = Path(data_dir) / "photos"
        self._rng = np.random.default_rng(seed)
        self._files: dict[str, list[Path]] = {}
        self._cache: OrderedDict[tuple[Path, str], np.ndarray] = OrderedDict()
        self._cache_size = cache_size

    def files(self, gesture: str) -> list[Path]:
        if gesture not in PHOTO_CLASSES:
            raise KeyError(f"unknown gesture {gesture!r}; known: {', '.join(GESTURES)}")
        if gesture not in self._files:
            # Sorted so that a seed picks the same photo on every machine.
            found = sorted(p for c in PHOTO_CLASSES[gesture] for p in (self.root / c).glob("*.jpg"))
            if not found:
                raise FileNotFoundError(f"no photos for {gesture} under {self.root}")
            self._files[gesture] = found
        return self._files[gesture]

    def pick(self, gesture: str) -> tuple[Path, np.ndarray]:
        """A random photo of ``gesture``, already turned for the sideways pointing gestures (BGR)."""
        files = self.files(gesture)
        path = files[int(self._rng.integers(len(files)))]
        return path, self.load(path, gesture)

    def load(self, path: Path, gesture: str) -> np.ndarray:
        key = (path, gesture)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise OSError(f"cannot read {path}")
        if gesture in PHOTO_ROTATION:
            image = cv2.rotate(image, PHOTO_ROTATION[gesture])
        self._cache[key] = image
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return image


class LandmarkTemplates(BaseModel):
    """Per-gesture 21-point templates (``models/gesture_templates.json``), kz42-normalised and MIRRORED
    (selfie convention, as the CSV they come from): use :meth:`unmirrored` for this camera's image."""

    model_config = ConfigDict(frozen=True)

    format: Literal["kz42-template-v1"]
    classes: dict[str, list[tuple[float, float]]] = Field(min_length=1)

    @classmethod
    def load(cls, path: Path | None = None) -> LandmarkTemplates:
        p = Path(path) if path is not None else DEFAULT_TEMPLATES
        if not p.is_file():
            raise FileNotFoundError(f"{p} not found: build it with scripts/make_gesture_templates.py")
        templates = cls.model_validate(json.loads(p.read_text()))
        missing = [g for g in GESTURES if g not in templates.classes]
        bad = [g for g, pts in templates.classes.items() if len(pts) != 21]
        if missing or bad:
            raise ValueError(f"{p}: missing classes {missing}, classes without 21 points {bad}")
        return templates

    def unmirrored(self, gesture: str) -> np.ndarray:
        """(21, 2) wrist-relative points in this camera's unmirrored image (y down): the CSV's x negated."""
        pts = np.asarray(self.classes[gesture], dtype=float)
        return pts * np.array([-1.0, 1.0])
