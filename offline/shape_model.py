"""The gesture model's own maths in numpy: the hand-shape features its MLP reads and the direction rules that turn
shapes into labels. The shipped ONNX graph does exactly this (offline/gesture_onnx.py builds it node for node and
the trainer checks the two agree); a running service runs the graph, so only training and tests import this.
"""

from __future__ import annotations

import numpy as np

from services.vision_worker.features import N_FEATURES, N_INPUT, N_LANDMARKS, N_Z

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
