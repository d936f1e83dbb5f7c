"""Pure image helpers of the compared methods (numpy + OpenCV, no torch): the landmark skeleton image of the paper's
method, the square hand crop, and YCrCb skin segmentation."""

from __future__ import annotations

import cv2
import numpy as np

from services.vision_worker.features import N_LANDMARKS

SKELETON_SIZE = 224  # the paper's input, (224, 224, 3)
SKELETON_MARGIN = 0.1  # blank border, as a share of the side
SKELETON_THICKNESS = 3
CROP_SIZE = 96  # crop methods' input side
CROP_PAD = 0.25  # the crop is the landmark box's longer side × (1 + 2 × CROP_PAD), centred on the box
MIN_CROP_SIDE = 8.0

# MediaPipe's 21-point hand topology (mediapipe.solutions.hands.HAND_CONNECTIONS), grouped by finger.
FINGERS: dict[str, tuple[tuple[int, int], ...]] = {
    "palm": ((0, 1), (0, 5), (0, 17), (5, 9), (9, 13), (13, 17)),
    "thumb": ((1, 2), (2, 3), (3, 4)),
    "index": ((5, 6), (6, 7), (7, 8)),
    "middle": ((9, 10), (10, 11), (11, 12)),
    "ring": ((13, 14), (14, 15), (15, 16)),
    "pinky": ((17, 18), (18, 19), (19, 20)),
}
# One colour per finger (RGB), so the CNN can tell the fingers apart, as MediaPipe's drawing styles do.
FINGER_COLOURS: dict[str, tuple[int, int, int]] = {
    "palm": (200, 200, 200),
    "thumb": (255, 80, 80),
    "index": (255, 200, 0),
    "middle": (0, 220, 0),
    "ring": (0, 160, 255),
    "pinky": (200, 0, 255),
}
JOINT_COLOUR = (255, 255, 255)
_SHIFT = 4  # sub-pixel bits for cv2 drawing


def skeleton_points(points_px: np.ndarray, size: int = SKELETON_SIZE, margin: float = SKELETON_MARGIN) -> np.ndarray:
    """Landmarks (21, 2+) mapped into a size×size image: the landmark box is centred and its longer side scaled to
    size × (1 - 2 margin), so the picture does not depend on where the hand was or how big it looked."""
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] != N_LANDMARKS or pts.shape[1] < 2:
        raise ValueError(f"expected 21 landmarks of shape (21, 2+), got {pts.shape}")
    xy = pts[:, :2]
    if not np.all(np.isfinite(xy)):
        raise ValueError("landmarks contain NaN or infinite coordinates")
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    span = float(np.max(hi - lo))
    scale = size * (1.0 - 2.0 * margin) / span if span > 0 else 0.0
    return (xy - (lo + hi) / 2.0) * scale + size / 2.0


def draw_skeleton(points_px: np.ndarray, size: int = SKELETON_SIZE, margin: float = SKELETON_MARGIN,
                  thickness: int = SKELETON_THICKNESS) -> np.ndarray:
    """The paper's input: the 21-point hand skeleton drawn on a blank (black) size×size RGB image (uint8)."""
    p = skeleton_points(points_px, size, margin)
    q = np.round(p * (1 << _SHIFT)).astype(np.int64)
    img = np.zeros((size, size, 3), dtype=np.uint8)
    for finger, bones in FINGERS.items():
        for a, b in bones:
            cv2.line(img, (int(q[a, 0]), int(q[a, 1])), (int(q[b, 0]), int(q[b, 1])), FINGER_COLOURS[finger],
                     thickness, cv2.LINE_AA, _SHIFT)
    r = max(1, thickness) << _SHIFT
    for x, y in q:
        cv2.circle(img, (int(x), int(y)), r, JOINT_COLOUR, -1, cv2.LINE_AA, _SHIFT)
    return img


def square_window(box: tuple[float, float, float, float], pad: float = CROP_PAD) -> tuple[int, int, int]:
    """Integer square (x0, y0, side) centred on box (x, y, w, h): side = longer side × (1 + 2 pad), at least 8 px."""
    x, y, w, h = (float(v) for v in box)
    side = max(max(w, h) * (1.0 + 2.0 * pad), MIN_CROP_SIDE)
    s = round(side)
    return round(x + w / 2.0 - s / 2.0), round(y + h / 2.0 - s / 2.0), s


def hand_crop(image: np.ndarray, box: tuple[float, float, float, float], size: int = CROP_SIZE,
              pad: float = CROP_PAD) -> np.ndarray:
    """The square window around the hand box resized to size×size; parts outside the image are black."""
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected an (h, w, 3) image, got {image.shape}")
    x0, y0, s = square_window(box, pad)
    h, w = image.shape[:2]
    win = np.zeros((s, s, 3), dtype=image.dtype)
    ix0, iy0, ix1, iy1 = max(0, x0), max(0, y0), min(w, x0 + s), min(h, y0 + s)
    if ix1 > ix0 and iy1 > iy0:
        win[iy0 - y0 : iy1 - y0, ix0 - x0 : ix1 - x0] = image[iy0:iy1, ix0:ix1]
    interp = cv2.INTER_AREA if s > size else cv2.INTER_LINEAR
    return cv2.resize(win, (size, size), interpolation=interp)


# Skin in YCrCb (Chai & Ngan 1999, the usual fixed thresholds): 133 <= Cr <= 173, 77 <= Cb <= 127.
SKIN_CR = (133, 173)
SKIN_CB = (77, 127)


def skin_mask(rgb: np.ndarray) -> np.ndarray:
    """Boolean (h, w) mask of skin-coloured pixels of an RGB uint8 image, opened by a 3×3 kernel (drops specks)."""
    ycrcb = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2YCrCb)
    cr, cb = ycrcb[..., 1], ycrcb[..., 2]
    m = ((cr >= SKIN_CR[0]) & (cr <= SKIN_CR[1]) & (cb >= SKIN_CB[0]) & (cb <= SKIN_CB[1])).astype(np.uint8)
    return cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).astype(bool)


def skin_segment(rgb: np.ndarray) -> np.ndarray:
    """The image with every non-skin pixel set to black (the colour-segmentation method's CNN input)."""
    return rgb * skin_mask(rgb)[..., None].astype(rgb.dtype)


def low_resolution(img: np.ndarray, side: int) -> np.ndarray:
    """Down to side×side and back up: what a far-away hand's crop looks like (training augmentation)."""
    h, w = img.shape[:2]
    small = cv2.resize(img, (side, side), interpolation=cv2.INTER_AREA)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
