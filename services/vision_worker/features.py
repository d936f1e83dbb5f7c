"""The "kz42" hand feature: 21 landmarks → 42 numbers, exactly as `landmarks/landmarks_kz42.csv` stores them.

Pure numpy on purpose: the classifier, the tests and the simulator use it without loading MediaPipe.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

N_LANDMARKS = 21
N_FEATURES = 2 * N_LANDMARKS
# The extended input ("kz42+z"): kz42, then the 21 landmarks' depth z minus the wrist's, divided by the same divisor
# as x and y (MediaPipe's z is in the units of x), then a flag: 1 = the z values are real, 0 = no depth known (a CSV
# row, a synthetic hand) and the z values are zeros. Depth tells the palm from the back of the hand (fingers curl
# towards the palm side), which 2-D landmarks cannot without handedness.
N_Z = N_LANDMARKS
N_INPUT = N_FEATURES + N_Z + 1


def kz42_features(points_px: np.ndarray | Sequence[Sequence[float]], *, mirrored: bool) -> np.ndarray:
    """Turn 21 hand landmarks in image pixels into the 42-value kz42 feature (float32).

    The normalisation is the one of Kazuhito00's keypoint logger, which wrote every row of the training CSV:
    each landmark minus the wrist (landmark 0), flattened as x0, y0, x1, y1, …, then divided by the largest
    absolute value of the 42 numbers. That makes the feature independent of where the hand is in the frame and
    of how big it looks, while keeping its aspect (x and y share one divisor) and its orientation.

    Args:
        points_px: shape (21, 2) or (21, 3) in pixels of the image the landmarks were found in (x right, y down);
            a z column is ignored. Pixels, not MediaPipe's normalised 0..1 values: normalised x and y are divided
            by different lengths (width vs height), which would squash the hand on a non-square frame.
        mirrored: whether that image was flipped horizontally (selfie view) before the landmarks were found.

    Why `mirrored` matters: every training row has mirrored_frame=1 — the logger flipped the webcam frame before
    running MediaPipe, so in the training data image-left is the user's *own* left, and a user's right hand
    looks like a left hand does in an unflipped picture. The drone's camera is not mirrored: facing the user,
    it sees the user's left on the image's right. For such input (`mirrored=False`) x is negated, which is
    exactly what flipping the frame would have done to the relative coordinates (the divisor is unchanged).
    Without it, pointing to one's own left would be read as point_right_user and every hand's shape would be
    the mirror of what the classifier learnt.

    Returns:
        float32 array of shape (42,). A degenerate hand (all points on the wrist) gives all zeros.

    Raises:
        ValueError: if the input is not 21 points of 2 or 3 finite coordinates.
    """
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] != N_LANDMARKS or pts.shape[1] not in (2, 3):
        raise ValueError(f"expected 21 landmarks of shape (21, 2) or (21, 3), got {pts.shape}")
    rel = pts[:, :2] - pts[0, :2]
    if not np.all(np.isfinite(rel)):
        raise ValueError("landmarks contain NaN or infinite coordinates")
    if not mirrored:
        rel[:, 0] = -rel[:, 0]
    flat = rel.reshape(-1)
    peak = float(np.max(np.abs(flat)))
    if peak == 0.0:
        return np.zeros(N_FEATURES, dtype=np.float32)
    return (flat / peak).astype(np.float32)


def kz42_batch(hands_px: Sequence[np.ndarray | Sequence[Sequence[float]]], *, mirrored: bool) -> np.ndarray:
    """kz42_features for several hands at once: shape (n, 42), (0, 42) for no hands."""
    if len(hands_px) == 0:
        return np.zeros((0, N_FEATURES), dtype=np.float32)
    return np.stack([kz42_features(h, mirrored=mirrored) for h in hands_px])


def hand_features(points_px: np.ndarray | Sequence[Sequence[float]], *, mirrored: bool) -> np.ndarray:
    """21 landmarks (21, 3) in pixels, z scaled like x as MediaPipe gives it → the N_INPUT "kz42+z" vector (float32).

    The first 42 values are exactly `kz42_features`; (21, 2) input has no depth: z zeros and flag 0. Mirroring
    does not change depth, so `mirrored` only affects x (as in kz42_features).
    """
    pts = np.asarray(points_px, dtype=np.float64)
    kz = kz42_features(pts, mirrored=mirrored)
    out = np.zeros(N_INPUT, dtype=np.float32)
    out[:N_FEATURES] = kz
    if pts.shape[1] == 3:
        rel = pts[:, :2] - pts[0, :2]
        peak = float(np.max(np.abs(rel)))
        z = pts[:, 2] - pts[0, 2]
        if peak > 0.0 and np.all(np.isfinite(z)):
            out[N_FEATURES : N_FEATURES + N_Z] = z / peak
            out[-1] = 1.0
    return out


def hand_batch(hands_px: Sequence[np.ndarray | Sequence[Sequence[float]]], *, mirrored: bool) -> np.ndarray:
    """hand_features for several hands at once: shape (n, N_INPUT), (0, N_INPUT) for no hands."""
    if len(hands_px) == 0:
        return np.zeros((0, N_INPUT), dtype=np.float32)
    return np.stack([hand_features(h, mirrored=mirrored) for h in hands_px])


def pad_to_input(features: np.ndarray) -> np.ndarray:
    """(n, 42) kz42 rows → (n, N_INPUT) with no depth (z zeros, flag 0); (n, N_INPUT) passes through."""
    f = np.asarray(features, dtype=np.float32)
    if f.ndim != 2 or f.shape[1] not in (N_FEATURES, N_INPUT):
        raise ValueError(f"features must have shape (n, {N_FEATURES}) or (n, {N_INPUT}), got {f.shape}")
    if f.shape[1] == N_INPUT:
        return f
    return np.concatenate([f, np.zeros((len(f), N_Z + 1), dtype=np.float32)], axis=1)


def normalize_kz42(features: np.ndarray) -> np.ndarray:
    """Re-apply the max-abs divisor to already wrist-relative vectors (n, 42): used after augmenting features."""
    f = np.asarray(features, dtype=np.float64)
    peak = np.max(np.abs(f), axis=-1, keepdims=True)
    peak[peak == 0.0] = 1.0
    return (f / peak).astype(np.float32)


# -- shape features and the direction rules (the model's pre- and post-processing) ----------------------------------
#
# The shipped model takes kz42 rows (so the pipeline, the simulator and the CSV feed it unchanged) and does, inside
# its ONNX graph, exactly what `shape_features` and `combine_shapes` do here in numpy (offline/train.py checks the
# two agree):
#
# 1. The hand *shape* is classified from features that ignore handedness, in-plane rotation and size: the hand is
#    mirrored if needed so that the index knuckle is on a fixed side of the wrist→middle-knuckle axis (a left hand
#    then looks like a right hand), rotated so that axis points up and scaled so its farthest landmark is at 1.
#    Shapes: SHAPES below. Mirror and rotation invariance lets every recorder's hands (and the 13k HaGRID people)
#    teach every shape, and a palm tilted by 20° is the same palm.
# 2. The *direction*, which the shape features have thrown away, is then read from the original kz42 points (the
#    mirrored/selfie convention, negative x = the user's own left) with fixed rules: a pointing shape becomes
#    pointing_up / point_left_user / point_right_user by the index finger's direction (landmark 5 → 8), pointing down
#    is no command (other); a thumb shape becomes thumbs_up / thumbs_down by the direction from the palm centre (mean
#    of knuckles 5, 9, 13, 17) to the thumb tip 4, within THUMB_MAX_DEG of up or down, a thumb held sideways is other
#    (that measure separates sideways thumbs from tilted thumbs-ups far better than knuckle 2 → tip 4: on the CSV,
#    97 % of thumbs-ups are within 46° of up, 97 % of sideways thumbs more than 79° off); an open palm or a victory
#    sign counts only while the fingers are not pointing down (wrist → middle knuckle within PALM_MAX_DEG of up; one
#    recorder's "Open" palms are held at every angle up to about 135°). The rules are soft
#    (logistic in the cosine, sharpness GATE_K) so a hand on a boundary gets a split, low score, which the commander's
#    confidence floor then ignores, instead of a confident coin flip.

SHAPES: tuple[str, ...] = ("palm", "fist", "thumb", "point", "victory", "other")
TIPS: tuple[int, ...] = (4, 8, 12, 16, 20)
TIP_PAIRS: tuple[tuple[int, int], ...] = tuple((a, b) for i, a in enumerate(TIPS) for b in TIPS[i + 1 :])
N_SHAPE_FEATURES = 2 * N_LANDMARKS + len(TIP_PAIRS)
# With depth: + 21 canonical z (z / the same scale, times the flag) + the flag.
N_SHAPE_FEATURES_Z = N_SHAPE_FEATURES + N_Z + 1
EPS = 1e-6

# Direction rules (see above). Boundaries: pointing up vs sideways at 45°, sideways vs down at 135°; thumb up/down
# within THUMB_MAX_DEG of vertical; palm/victory within PALM_MAX_DEG of up.
GATE_K = 12.0
PALM_MAX_DEG = 140.0
THUMB_MAX_DEG = 62.0
# The thumb rule is a softmax over (up, sideways, down) = (-dy, |dx| + bias, dy): up and sideways tie where
# cos θ = sin θ + bias, i.e. at θ = THUMB_MAX_DEG.
THUMB_SIDE_BIAS = float(np.cos(np.radians(THUMB_MAX_DEG)) - np.sin(np.radians(THUMB_MAX_DEG)))
LEFT_RIGHT_K = 12.0
PALM_CENTRE = (5, 9, 13, 17)


def _unit(dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.sqrt(dx * dx + dy * dy) + EPS
    return dx / n, dy / n


def shape_features(kz42: np.ndarray) -> np.ndarray:
    """(n, 42) kz42 rows → (n, N_SHAPE_FEATURES) handedness-, rotation- and size-free shape features (float32).
    (n, N_INPUT) "kz42+z" rows → (n, N_SHAPE_FEATURES_Z): the same, then 21 z on the same scale (zero when the
    row's flag is 0) and the flag.

    Layout: 21 canonical x, 21 canonical y, then the distances between the 5 finger tips (10) [, 21 z, flag].
    """
    arr = np.asarray(kz42, dtype=np.float64)
    if arr.ndim == 2 and arr.shape[1] == N_INPUT:
        flag = arr[:, -1:]
        p = arr[:, :N_FEATURES].reshape(-1, N_LANDMARKS, 2)
    else:
        flag = None
        p = arr.reshape(-1, N_LANDMARKS, 2)
    x, y = p[..., 0], p[..., 1]
    ax, ay = x[:, 9:10], y[:, 9:10]
    cx, cy = x[:, 5:6] - x[:, 17:18], y[:, 5:6] - y[:, 17:18]
    s = np.where(ax * cy - ay * cx < 0, -1.0, 1.0)
    xf = x * s
    ux, uy = _unit(ax * s, ay)
    xc = xf * -uy + y * ux
    yc = -(xf * ux + y * uy)
    m = np.sqrt(xc * xc + yc * yc).max(axis=1, keepdims=True) + EPS
    xc, yc = xc / m, yc / m
    i = [a for a, _ in TIP_PAIRS]
    j = [b for _, b in TIP_PAIRS]
    d = np.sqrt((xc[:, i] - xc[:, j]) ** 2 + (yc[:, i] - yc[:, j]) ** 2)
    parts = [xc, yc, d]
    if flag is not None:
        parts += [arr[:, N_FEATURES : N_FEATURES + N_Z] / m * flag, flag]
    return np.concatenate(parts, axis=1).astype(np.float32)


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-z))


def direction_gates(kz42: np.ndarray) -> dict[str, np.ndarray]:
    """The direction rules' weights, each (n, 1), from the original kz42 points (of a kz42 or kz42+z row)."""
    arr = np.asarray(kz42, dtype=np.float64)
    p = arr.reshape(len(arr), -1)[:, :N_FEATURES].reshape(-1, N_LANDMARKS, 2)
    x, y = p[..., 0], p[..., 1]
    _, ay = _unit(x[:, 9:10], y[:, 9:10])
    palm_up = _sigmoid(GATE_K * (-ay - np.cos(np.radians(PALM_MAX_DEG))))
    px = x[:, list(PALM_CENTRE)].mean(axis=1, keepdims=True)
    py = y[:, list(PALM_CENTRE)].mean(axis=1, keepdims=True)
    tx, ty = _unit(x[:, 4:5] - px, y[:, 4:5] - py)
    thumb = _softmax(GATE_K * np.concatenate([-ty, np.abs(tx) + THUMB_SIDE_BIAS, ty], axis=1))
    dx, dy = _unit(x[:, 8:9] - x[:, 5:6], y[:, 8:9] - y[:, 5:6])
    point = _softmax(GATE_K * np.concatenate([-dy, np.abs(dx), dy], axis=1))
    left = _sigmoid(-LEFT_RIGHT_K * dx)
    return {
        "palm_up": palm_up,
        "thumb_up": thumb[:, 0:1],
        "thumb_side": thumb[:, 1:2],
        "thumb_down": thumb[:, 2:3],
        "point_up": point[:, 0:1],
        "point_side": point[:, 1:2],
        "point_down": point[:, 2:3],
        "left": left,
    }


def combine_shapes(shape_probs: np.ndarray, kz42: np.ndarray) -> np.ndarray:
    """Shape probabilities (n, 6 + k, SHAPES order then k user classes) + direction rules → label probabilities
    (n, 9 + k) in the order open_palm, fist, thumbs_up, thumbs_down, pointing_up, victory, point_left_user,
    point_right_user, other, then the k user classes (from `skyhand train --extra`, no direction rule: passed
    through). Rows still sum to 1: whatever a rule takes from a command goes to other."""
    s = np.asarray(shape_probs, dtype=np.float64)
    g = direction_gates(kz42)
    palm, fist, thumb, point, victory, other = (s[:, k : k + 1] for k in range(6))
    out = [
        palm * g["palm_up"],
        fist,
        thumb * g["thumb_up"],
        thumb * g["thumb_down"],
        point * g["point_up"],
        victory * g["palm_up"],
        point * g["point_side"] * g["left"],
        point * g["point_side"] * (1.0 - g["left"]),
        other + (palm + victory) * (1.0 - g["palm_up"]) + thumb * g["thumb_side"] + point * g["point_down"],
        s[:, len(SHAPES) :],
    ]
    return np.concatenate(out, axis=1).astype(np.float32)


# Commands whose back-of-hand twin is not a command and that the classifier cannot tell from it: no training
# photo shows HaGRID's peace_inverted (`other`), so a victory sign seen from the back was read as victory. (The
# open palm's twin, stop_inverted, is in the training photos and depth separates them; adding the rule there lost
# 4 % of held-out open palms for 3 fewer false actions, so it is left out.)


def palm_faces_camera(points_px: np.ndarray | Sequence[Sequence[float]], handedness: str) -> bool | None:
    """Whether the palm (not the back of the hand) faces the camera; None when the handedness is unknown.

    The turn from the index knuckle to the little-finger knuckle, seen from the wrist, goes one way for a right
    palm and the other for a right back of the hand. Mirroring an image flips both that turn and MediaPipe's
    handedness, so the answer does not depend on whether the camera mirrors. Measured on the shared photos: all
    144 peace photos and 77 of 79 stop photos face the camera, all 10 peace_inverted and 79 of 80 stop_inverted
    photos do not.
    """
    if handedness not in ("Left", "Right"):
        return None
    pts = np.asarray(points_px, dtype=np.float64)[:, :2]
    a, b = pts[5] - pts[0], pts[17] - pts[0]
    turn = a[0] * b[1] - a[1] * b[0]  # image axes: x right, y down
    return bool((turn > 0) != (handedness == "Right"))
