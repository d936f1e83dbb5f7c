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
