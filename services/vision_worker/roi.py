"""Region-of-interest window maths for hand tracking (pure functions, no MediaPipe).

Why: on a 1280×720 frame MediaPipe's whole-frame palm detector works on a 192×192 downscale, so a hand under about
100 px tall is mostly lost (73 % found at 100 px, 30 % at 70 px, 0 % at 28 px). Given a square window around the
hand at full resolution, the same detector finds even a 28 px hand most of the time. So once a hand is found, the
next frame looks only in a window around where it was.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DEFAULT_SCALE = 3.0
DEFAULT_MIN_SIDE = 256


@dataclass(frozen=True, slots=True)
class Box:
    """Axis-aligned box in pixels: top-left corner plus size."""

    x: float
    y: float
    w: float
    h: float

    @property
    def cx(self) -> float:
        return self.x + self.w / 2.0

    @property
    def cy(self) -> float:
        return self.y + self.h / 2.0

    @property
    def side(self) -> float:
        """The longer side: a hand's size whichever way it is turned."""
        return max(self.w, self.h)

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, self.w, self.h)


@dataclass(frozen=True, slots=True)
class Window:
    """Integer crop window in full-frame pixels; the crop is image[y:y+h, x:x+w]."""

    x: int
    y: int
    w: int
    h: int

    def crop(self, image: np.ndarray) -> np.ndarray:
        return image[self.y : self.y + self.h, self.x : self.x + self.w]


def box_from_points(points_px: np.ndarray | Sequence[Sequence[float]]) -> Box:
    """Tight bounding box of landmark points (n, 2+) in pixels."""
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] == 0 or pts.shape[1] < 2:
        raise ValueError(f"expected points of shape (n, 2+), got {pts.shape}")
    x0, y0 = pts[:, 0].min(), pts[:, 1].min()
    x1, y1 = pts[:, 0].max(), pts[:, 1].max()
    return Box(float(x0), float(y0), float(x1 - x0), float(y1 - y0))


def union_box(boxes: Sequence[Box]) -> Box:
    """Smallest box holding all boxes (several tracked hands share one window)."""
    if not boxes:
        raise ValueError("union_box needs at least one box")
    x0 = min(b.x for b in boxes)
    y0 = min(b.y for b in boxes)
    x1 = max(b.x + b.w for b in boxes)
    y1 = max(b.y + b.h for b in boxes)
    return Box(x0, y0, x1 - x0, y1 - y0)


def roi_window(
    box: Box,
    image_size: tuple[int, int],
    *,
    scale: float = DEFAULT_SCALE,
    min_side: int = DEFAULT_MIN_SIDE,
) -> Window:
    """Square window centred on `box`, side = max(scale × the box's longer side, min_side), kept inside the image.

    The window stays square because the palm detector letterboxes its input to a square: a non-square crop would
    waste detector pixels on padding. If the wanted side is larger than the image's shorter side it is cut down
    to that; the window is then shifted (not shrunk) to lie inside the image, so the hand stays in it even at an
    edge. `image_size` is (width, height).
    """
    width, height = int(image_size[0]), int(image_size[1])
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {image_size}")
    if scale <= 0 or min_side <= 0:
        raise ValueError("scale and min_side must be positive")
    want = max(scale * box.side, float(min_side))
    side = int(min(round(want), width, height))
    x0 = round(box.cx - side / 2.0)
    y0 = round(box.cy - side / 2.0)
    x0 = min(max(x0, 0), width - side)
    y0 = min(max(y0, 0), height - side)
    return Window(x0, y0, side, side)


class WindowAnchor:
    """Keeps the tracking window where it is while the tracked hand stays well inside it.

    Why: the landmarker can follow a hand from one frame's landmarks to the next (MediaPipe's VIDEO mode) instead of
    running the palm detector on every frame, which is most of a frame's cost; but it follows in the coordinates of
    its input image, so the window it is given must not move under the hand. The window moves (and the landmarker
    starts again from a palm detection) only when the hand nears its edge or its size has changed by more than
    `max_resize` against the window's; `generation` counts the moves, so a follower can tell its window has gone.
    """

    def __init__(self, *, scale: float = DEFAULT_SCALE, min_side: int = DEFAULT_MIN_SIDE, margin: float = 0.1,
                 max_resize: float = 1.5) -> None:
        if not 0.0 <= margin < 0.5 or max_resize < 1.0:
            raise ValueError("margin in [0, 0.5) and max_resize >= 1")
        self.scale = scale
        self.min_side = min_side
        self.margin = margin
        self.max_resize = max_resize
        self.generation = 0
        self._window: Window | None = None

    @property
    def window(self) -> Window | None:
        return self._window

    def reset(self) -> None:
        """The track is gone: the next `place` starts a new window."""
        self._window = None

    def place(self, box: Box, image_size: tuple[int, int]) -> Window:
        """The window for a hand now at `box`: the current one if it still holds the hand well, else a new one
        centred on it (as `roi_window`)."""
        wanted = roi_window(box, image_size, scale=self.scale, min_side=self.min_side)
        current = self._window
        if current is None or not self._holds(current, box, wanted):
            self._window = wanted
            self.generation += 1
        assert self._window is not None
        return self._window

    def _holds(self, window: Window, box: Box, wanted: Window) -> bool:
        if not window.w / self.max_resize <= wanted.w <= window.w * self.max_resize:
            return False
        inset = self.margin * window.w
        return (box.x >= window.x + inset and box.y >= window.y + inset
                and box.x + box.w <= window.x + window.w - inset and box.y + box.h <= window.y + window.h - inset)


def crop_to_frame(points_norm: np.ndarray | Sequence[Sequence[float]], window: Window) -> np.ndarray:
    """Map landmarks normalised to the crop (0..1, as MediaPipe returns them) to full-frame pixels.

    Input (n, 2) or (n, 3); a z column (MediaPipe scales it like x, i.e. by the crop width) is rescaled to pixels
    by the same crop width, so it stays comparable with x in the full frame.
    """
    pts = np.asarray(points_norm, dtype=np.float64).copy()
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"expected points of shape (n, 2) or (n, 3), got {pts.shape}")
    pts[:, 0] = window.x + pts[:, 0] * window.w
    pts[:, 1] = window.y + pts[:, 1] * window.h
    if pts.shape[1] == 3:
        pts[:, 2] = pts[:, 2] * window.w
    return pts


def frame_px_to_norm(points_px: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Full-frame pixels (n, 2) or (n, 3) → MediaPipe-style normalised coordinates (z divided by the width)."""
    width, height = float(image_size[0]), float(image_size[1])
    pts = np.asarray(points_px, dtype=np.float64).copy()
    pts[:, 0] /= width
    pts[:, 1] /= height
    if pts.shape[1] == 3:
        pts[:, 2] /= width
    return pts


def search_tiles(image_size: tuple[int, int], side: int) -> list[Window]:
    """Overlapping square tiles of ``side`` px covering the image, the centre ones first.

    Why: while no hand is tracked, the whole-frame detector misses any hand under ~70 px. A tile of ``side``
    px is searched at ``side / frame width`` times the detector's resolution on the whole frame, so cycling
    through tiles (one per frame, so the per-frame cost stays one detector pass) finds small hands too.
    """
    width, height = int(image_size[0]), int(image_size[1])
    side = int(min(side, width, height))
    if side <= 0:
        raise ValueError(f"tile side must be positive, got {side}")

    def starts(length: int) -> list[int]:
        count = -(-length // side)  # ceil: tiles overlap by whatever the last one would stick out
        if count == 1:
            return [0]
        return [round(i * (length - side) / (count - 1)) for i in range(count)]

    tiles = [Window(x, y, side, side) for y in starts(height) for x in starts(width)]
    centre = (width / 2.0, height / 2.0)
    return sorted(tiles, key=lambda t: (t.x + side / 2 - centre[0]) ** 2 + (t.y + side / 2 - centre[1]) ** 2)


@dataclass(frozen=True, slots=True)
class SearchStep:
    """One detector pass of the search: which model ("hand" or "pose") on which window (None: the whole frame), and
    whether the hand pass reads the mirror image."""

    kind: str
    window: Window | None
    mirrored: bool = False


class SearchSchedule:
    """What to search on a frame when nothing is tracked: the whole frame every ``whole_every`` frames, else the
    next tile in rotation — hand tiles, alternating with pose tiles when ``pose_tile_side`` is set (person-first
    search). Hand passes read the mirror image every other time round: every other whole-frame pass, and every other
    cycle of the tiles. The palm detector is not mirror-symmetric, so a hand it missed as taken may be found in the
    mirror image (docs/numbers.md, "Long range"). Pure and deterministic; ``reset`` starts over (e.g. after a track
    is found)."""

    def __init__(self, image_size: tuple[int, int], tile_side: int = 256, whole_every: int = 3,
                 pose_tile_side: int = 0) -> None:
        if whole_every < 1:
            raise ValueError("whole_every must be >= 1")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.tiles = search_tiles(image_size, tile_side) if tile_side > 0 else []
        self.pose_tiles = search_tiles(image_size, pose_tile_side) if pose_tile_side > 0 else []
        self.whole_every = whole_every
        self._frame = 0
        self._next_tile = 0
        self._next_pose = 0
        self._whole_passes = 0

    def next(self) -> Window | None:
        """The window of the next hand pass (None: the whole frame); pose steps are skipped."""
        step = self.next_step()
        while step.kind != "hand":
            step = self.next_step()
        return step.window

    def next_step(self, pose: bool = True) -> SearchStep:
        """The next step; with ``pose`` False a pose step's turn goes to the next hand tile instead (the pose
        rotation waits where it was)."""
        frame, self._frame = self._frame, self._frame + 1
        if frame % self.whole_every == 0 or not (self.tiles or self.pose_tiles):
            return self._whole_frame()
        use_pose = bool(self.pose_tiles) and (not self.tiles or (frame - frame // self.whole_every) % 2 == 1)
        if use_pose and not pose:
            if not self.tiles:
                return self._whole_frame()
            use_pose = False
        if use_pose:
            tile = self.pose_tiles[self._next_pose % len(self.pose_tiles)]
            self._next_pose += 1
            return SearchStep("pose", tile)
        cycle, index = divmod(self._next_tile, len(self.tiles))
        self._next_tile += 1
        return SearchStep("hand", self.tiles[index], mirrored=cycle % 2 == 1)

    def _whole_frame(self) -> SearchStep:
        passes, self._whole_passes = self._whole_passes, self._whole_passes + 1
        return SearchStep("hand", None, mirrored=passes % 2 == 1)

    def reset(self) -> None:
        self._frame = 0


# -- person-first search ------------------------------------------------------------------------------------------
# MediaPipe pose landmark indices (BlazePose 33-point topology).
SHOULDERS = (11, 12)
# (wrist, pinky, index, thumb, elbow) per side.
ARMS = ((15, 17, 19, 21, 13), (16, 18, 20, 22, 14))
# An adult hand (wrist to finger tips, 0.19 m) is about half the shoulder width (0.36-0.40 m).
HAND_PER_SHOULDER = 0.5


def hand_boxes_from_pose(points_px: np.ndarray, visibility: np.ndarray | None = None,
                         min_visibility: float = 0.3) -> list[Box]:
    """Where the hands should be, from 33 pose landmarks in frame pixels: one square box per visible wrist.

    Why: a person stays large long after the hands get small, and pose landmarks place the wrist and the hand's
    knuckles even when the hand is too small for the palm detector. The box is centred between the wrist and the
    pose's finger points, sized from the shoulder width (hand length ≈ half of it) or, if larger, from the
    wrist-to-finger distance. Raised hands come first (a wrist above its elbow is more likely the one gesturing).
    """
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 33 or pts.shape[1] < 2:
        raise ValueError(f"expected 33 pose points (33, 2+), got {pts.shape}")
    vis = np.ones(len(pts)) if visibility is None else np.asarray(visibility, dtype=np.float64)
    shoulder = float(np.hypot(*(pts[SHOULDERS[0], :2] - pts[SHOULDERS[1], :2])))
    boxes: list[tuple[float, Box]] = []
    for wrist, pinky, index, thumb, elbow in ARMS:
        if vis[wrist] < min_visibility:
            continue
        fingers = pts[[pinky, index, thumb], :2].mean(axis=0)
        reach = float(np.hypot(*(fingers - pts[wrist, :2])))
        side = max(HAND_PER_SHOULDER * shoulder, 2.0 * reach, 4.0)
        centre = (pts[wrist, :2] + fingers) / 2.0 + (fingers - pts[wrist, :2]) * 0.25
        raised = pts[wrist, 1] - pts[elbow, 1]  # negative: wrist above the elbow
        boxes.append((raised, Box(float(centre[0] - side / 2), float(centre[1] - side / 2), side, side)))
    return [b for _, b in sorted(boxes, key=lambda rb: rb[0])]


def person_box_from_pose(points_px: np.ndarray, visibility: np.ndarray | None = None,
                         min_visibility: float = 0.3) -> Box:
    """Tight box of the visible pose landmarks (all of them if none is visible enough)."""
    pts = np.asarray(points_px, dtype=np.float64)[:, :2]
    vis = np.ones(len(pts)) if visibility is None else np.asarray(visibility, dtype=np.float64)
    keep = pts[vis >= min_visibility]
    return box_from_points(keep if len(keep) else pts)


def upscale_window(box: Box, image_size: tuple[int, int], *, scale: float, min_side: int) -> Window:
    """Like roi_window but never cut to the image: a small box near an edge keeps its full context side
    (the part outside the image is read as black by `crop_padded`)."""
    side = round(max(scale * box.side, float(min_side)))
    side = min(side, int(min(image_size)))
    return Window(round(box.cx - side / 2.0), round(box.cy - side / 2.0), side, side)


def crop_padded(image: np.ndarray, window: Window) -> np.ndarray:
    """image[window], with the part of the window outside the image filled black (a window may overhang)."""
    h, w = image.shape[:2]
    out = np.zeros((window.h, window.w, *image.shape[2:]), dtype=image.dtype)
    x0, y0 = max(window.x, 0), max(window.y, 0)
    x1, y1 = min(window.x + window.w, w), min(window.y + window.h, h)
    if x1 > x0 and y1 > y0:
        out[y0 - window.y : y1 - window.y, x0 - window.x : x1 - window.x] = image[y0:y1, x0:x1]
    return out
