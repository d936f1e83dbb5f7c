"""Landmark and appearance classifiers fused by hand size (pure numpy, no models).

Why: MediaPipe's landmarks are reliable on a hand of 50 px or more and fade below about 30 px (at 5 m on a
Tello camera a hand is 28 px tall), while the appearance classifier reads the low-resolution pixels and is the only
evidence left once the detector has lost the hand. Each gives calibrated probabilities; a weighted geometric mean (a
log-linear pool) gives the appearance classifier more say as the hand shrinks, and a confidence floor turns a
weak verdict into "other" (no action), so a hand too small to read gives no command rather than a wrong one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from shared.vocabulary import OTHER


def landmark_weight(hand_px: float, landmarks_only_px: float, weight_at_0px: float) -> float:
    """Weight of the landmark classifier for a hand `hand_px` tall: `weight_at_0px` for a vanishing hand, rising
    linearly to 1 at `landmarks_only_px` and staying 1 above."""
    if landmarks_only_px <= 0:
        raise ValueError("landmarks_only_px must be positive")
    if not 0.0 <= weight_at_0px <= 1.0:
        raise ValueError("weight_at_0px must be in [0, 1]")
    share = float(np.clip(hand_px / landmarks_only_px, 0.0, 1.0))
    return weight_at_0px + (1.0 - weight_at_0px) * share


def to_labels(probs: np.ndarray, labels: Sequence[str], target: Sequence[str]) -> np.ndarray:
    """Probabilities over `labels` re-ordered onto `target` labels; a target label the model lacks gets 0."""
    index = {name: i for i, name in enumerate(labels)}
    out = np.zeros(len(target), dtype=np.float64)
    for j, name in enumerate(target):
        if name in index:
            out[j] = float(probs[index[name]])
    total = out.sum()
    return out / total if total > 0 else out


def fuse(p_landmarks: np.ndarray | None, p_appearance: np.ndarray | None, w_landmarks: float,
         eps: float = 1e-4) -> np.ndarray:
    """Log-linear pool of two probability vectors over the same labels: p ∝ p_lm^w · p_app^(1-w).

    Either may be None (that classifier has nothing to say): then the other is returned as it is."""
    if p_landmarks is None and p_appearance is None:
        raise ValueError("fuse needs at least one probability vector")
    if p_appearance is None or w_landmarks >= 1.0:
        assert p_landmarks is not None or p_appearance is not None
        return np.asarray(p_landmarks if p_landmarks is not None else p_appearance, dtype=np.float64)
    if p_landmarks is None or w_landmarks <= 0.0:
        return np.asarray(p_appearance, dtype=np.float64)
    log_p = w_landmarks * np.log(np.asarray(p_landmarks) + eps) + (1.0 - w_landmarks) * np.log(
        np.asarray(p_appearance) + eps)
    p = np.exp(log_p - log_p.max())
    return p / p.sum()


def decide(probs: np.ndarray, labels: Sequence[str], floor: float) -> tuple[str, float]:
    """Best label and its probability; under `floor`, "other" (kept with the probability of the best label)."""
    i = int(np.argmax(probs))
    score = float(probs[i])
    if score < floor and OTHER in labels:
        return OTHER, score
    return labels[i], score
