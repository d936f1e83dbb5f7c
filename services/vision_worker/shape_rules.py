"""Plain geometry of a hand's landmarks that each command's shape needs (pure numpy, on kz42 or kz42+z rows).

The landmark model reads any hand as the command it looks most like, including shapes no training row shows.
These measures say what a command's own shape is made of, so a reading whose hand lacks it can be refused:
which fingers are out, which way the hand points, where the thumb tip lies, how wide the palm looks. All but two
are 2-D and mirror-invariant (a left hand measures as a right one), so they hold for the mirrored CSV rows and the
camera's frames alike; MediaPipe's depth (z) tells how squarely the palm faces the camera and backs up the
handedness in telling the back of a hand, where a row has it.
`skyhand eval open-set` (offline/openset.py, offline/rejection.py) measures each as a rejection rule.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.vision_worker.features import N_FEATURES, N_INPUT, N_LANDMARKS

EPS = 1e-6
# tip, pip, mcp of the index, middle, ring and little finger
FINGER_JOINTS: tuple[tuple[int, int, int], ...] = ((8, 6, 5), (12, 10, 9), (16, 14, 13), (20, 18, 17))
POINTING_LABELS = frozenset({"pointing_up", "point_left_user", "point_right_user"})
# The commands whose hand faces the camera squarely (a thumb is held sideways: it is not among them)
FACING_LABELS = POINTING_LABELS | {"victory", "fist"}
OUTLINE_LABELS = POINTING_LABELS | {"victory"}  # a palm seen edge-on is no pointing hand nor V
CIRCLE_LABELS = OUTLINE_LABELS | {"open_palm"}  # thumb and index tips apart


def _among(labels: np.ndarray, wanted: frozenset[str]) -> np.ndarray:
    """(n,) bool: each label is one of `wanted` (a set lookup: np.isin costs tens of microseconds on the one or two
    hands of a frame)."""
    return np.fromiter((label in wanted for label in labels), dtype=bool, count=len(labels))


def _points(kz42: np.ndarray) -> np.ndarray:
    a = np.asarray(kz42, dtype=np.float64)
    return a.reshape(len(a), -1)[:, :N_FEATURES].reshape(-1, N_LANDMARKS, 2)


def fingers_extended(kz42: np.ndarray) -> np.ndarray:
    """(n, 42) kz42 rows → (n, 4) bool: index, middle, ring, little finger extended: |tip - wrist| > |pip - wrist|
    and > 1.25 |mcp - wrist| (the shared landmark data's own rule, landmarks/README.md)."""
    p = _points(kz42)
    d = np.linalg.norm(p - p[:, :1], axis=2)
    return np.stack([(d[:, t] > d[:, q]) & (d[:, t] > 1.25 * d[:, m]) for t, q, m in FINGER_JOINTS], axis=1)


def finger_pattern_fits(kz42: np.ndarray, labels: np.ndarray, palm_fingers: int = 4) -> np.ndarray:
    """(n,) bool: the hand shows the fingers its label's command is made of: an open palm `palm_fingers` or more
    out, a fist and a thumb none, pointing the index alone, victory the index and middle and neither of the
    others. Any other label (`other`, a user's class) fits."""
    ext = fingers_extended(kz42)
    n_out = ext.sum(axis=1)
    labels = np.asarray(labels).astype(str)
    ok = np.ones(len(labels), dtype=bool)
    rules = {"open_palm": n_out >= palm_fingers, "fist": n_out == 0, "thumbs_up": n_out == 0,
             "thumbs_down": n_out == 0, "victory": ext[:, 0] & ext[:, 1] & ~ext[:, 2] & ~ext[:, 3]}
    pointing = ext[:, 0] & (ext[:, 1:].sum(axis=1) == 0)
    for lab in POINTING_LABELS:
        rules[lab] = pointing
    for lab, good in rules.items():
        sel = labels == lab
        ok[sel] = good[sel]
    return ok


def hand_up_cosine(kz42: np.ndarray) -> np.ndarray:
    """(n,) cosine of the angle between wrist → middle knuckle and the image's up."""
    p = _points(kz42)
    a = p[:, 9] - p[:, 0]
    return -a[:, 1] / (np.linalg.norm(a, axis=1) + EPS)


def thumb_across_palm(kz42: np.ndarray) -> np.ndarray:
    """(n,) how far the thumb tip lies along knuckle 5 → 17 (0 at the index knuckle, 1 at the little finger's):
    past about 0.2 the thumb is folded across the palm (a `four`, not an open palm)."""
    p = _points(kz42)
    v = p[:, 17] - p[:, 5]
    return ((p[:, 4] - p[:, 5]) * v).sum(axis=1) / ((v * v).sum(axis=1) + EPS)


def thumb_index_gap(kz42: np.ndarray) -> np.ndarray:
    """(n,) thumb tip to index tip in palm widths (knuckle 5 to 17): small for an `ok` or a pinch."""
    p = _points(kz42)
    width = np.linalg.norm(p[:, 17] - p[:, 5], axis=1) + EPS
    return np.linalg.norm(p[:, 4] - p[:, 8], axis=1) / width


def thumb_tip_to_index_tip_over_pip(kz42: np.ndarray) -> np.ndarray:
    """(n,) thumb tip to index tip over thumb tip to the index's middle joint (6): under 1 where the thumb reaches
    for the index tip (an `ok` whose circle is open), about 1.5 on an open palm."""
    p = _points(kz42)
    return np.linalg.norm(p[:, 4] - p[:, 8], axis=1) / (np.linalg.norm(p[:, 4] - p[:, 6], axis=1) + EPS)


def thumb_to_middle_knuckle(kz42: np.ndarray) -> np.ndarray:
    """(n,) thumb tip to the middle finger's knuckle (9) in palm widths: small when the thumb lies on the palm."""
    p = _points(kz42)
    width = np.linalg.norm(p[:, 17] - p[:, 5], axis=1) + EPS
    return np.linalg.norm(p[:, 4] - p[:, 9], axis=1) / width


def v_spread(kz42: np.ndarray) -> np.ndarray:
    """(n,) index tip to middle tip in palm widths: about 0.9 for a V sign, under 0.4 for two fingers together."""
    p = _points(kz42)
    width = np.linalg.norm(p[:, 17] - p[:, 5], axis=1) + EPS
    return np.linalg.norm(p[:, 8] - p[:, 12], axis=1) / width


def palm_aspect(kz42: np.ndarray) -> np.ndarray:
    """(n,) the palm's width (knuckle 5 to 17) over its length (wrist to knuckle 9) in the image: about 0.6-0.9
    for a palm facing the camera, small for one seen edge-on."""
    p = _points(kz42)
    return np.linalg.norm(p[:, 17] - p[:, 5], axis=1) / (np.linalg.norm(p[:, 9] - p[:, 0], axis=1) + EPS)


def thumb_depth(feat: np.ndarray) -> np.ndarray:
    """(n,) from kz42+z rows: the thumb tip's depth less the four knuckles' mean, in palm lengths (wrist to knuckle
    9); positive = behind them, as on the back of an open hand. NaN where the row has no depth (flag 0)."""
    f = np.asarray(feat, dtype=np.float64).reshape(len(feat), -1)
    out = np.full(len(f), np.nan)
    if f.shape[1] < N_INPUT:
        return out
    z = f[:, N_FEATURES : N_FEATURES + N_LANDMARKS]
    p = _points(f)
    length = np.linalg.norm(p[:, 9] - p[:, 0], axis=1) + EPS
    real = f[:, N_INPUT - 1] > 0.5
    out[real] = ((z[:, 4] - z[:, [5, 9, 13, 17]].mean(axis=1)) / length)[real]
    return out


def palm_facing(feat: np.ndarray) -> np.ndarray:
    """(n,) from kz42+z rows: how squarely the palm faces the camera in 3-D, |z| of the unit normal of the plane
    through the wrist and knuckles 5 and 17: about 0.95 for a palm (or its back) towards the camera, small for one
    turned edge-on. NaN where the row has no depth (flag 0)."""
    f = np.asarray(feat, dtype=np.float64).reshape(len(feat), -1)
    out = np.full(len(f), np.nan)
    if f.shape[1] < N_INPUT:
        return out
    xy = _points(f)
    z = f[:, N_FEATURES : N_FEATURES + N_LANDMARKS]
    (ax, ay), az = (xy[:, 5] - xy[:, 0]).T, z[:, 5] - z[:, 0]
    (bx, by), bz = (xy[:, 17] - xy[:, 0]).T, z[:, 17] - z[:, 0]
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx  # (a × b), written out: np.cross is slow
    real = f[:, N_INPUT - 1] > 0.5
    out[real] = (np.abs(nz) / (np.sqrt(nx * nx + ny * ny + nz * nz) + EPS))[real]
    return out


def turned_away(feat: np.ndarray, labels: np.ndarray, limit: float) -> np.ndarray:
    """(n,) bool: a pointing, V or fist label on a hand whose palm faces the camera less than `limit`
    (palm_facing); a row without depth is not turned away."""
    turned = np.nan_to_num(palm_facing(feat), nan=1.0) < limit
    return _among(labels, FACING_LABELS) & turned


class CommandShapes(BaseModel):
    """The shape rule as the pipeline applies it (PipelineSpec.shape_rule): a command counts only where the hand
    has that command's own shape. Each limit is one of the measures above (0 or None: that check off); `skyhand eval
    open-set --rules shape-rule` scores this composition against shapes no training row shows, and
    records/experiments.md ("Rejection rules on shapes it has never seen") each check alone."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    palm_fingers: int = Field(4, ge=1, le=4)  # an open palm shows at least this many fingers
    # A V sign's hand within this of up (sideways: a gun). 180 = any way: on the CSV, 60 cost a point of command
    # accuracy and took out no false action.
    victory_max_deg: float = Field(180.0, gt=0.0, le=180.0)
    thumb_across_max: float = 0.2  # an open palm's thumb tip no farther along knuckle 5 -> 17 (past it: a four)
    thumb_middle_min_gap: float = Field(0.6, ge=0.0)  # nor within this many palm widths of knuckle 9 (a four)
    thumb_index_min_gap: float = 0.4  # palm, V and pointing: thumb and index tips this many palm widths apart
    # An open palm's thumb tip at least this many times as far from the index tip as from the index's middle joint
    # (nearer the tip: an `ok` sign with its circle open).
    palm_tip_pip_min: float = Field(0.8, ge=0.0)
    # Pointing and V: the palm at least this wide for its length in the image (edge-on, the index up: a `mute`).
    palm_min_aspect: float = Field(0.5, ge=0.0)
    victory_min_spread: float = Field(0.45, ge=0.0)  # V: index and middle tips this many palm widths apart
    # V: the thumb tip at least this far along knuckle 5 -> 17, holding the folded fingers (a V with the thumb held
    # out is a three, and most of HaGRID's `none` hands read as a V). None: off.
    victory_thumb_across_min: float | None = -0.6
    # An open palm whose back faces the camera (handedness and knuckles' turn) with the thumb tip's depth past this
    # (thumb_depth, in palm lengths; -0.15: less than 0.15 in front of the knuckles, where a palm's thumb lies about
    # 0.18 in front) is the back of a hand: HaGRID's `stop_inverted`. None: off.
    back_thumb_depth: float | None = -0.15
    # Pointing, V and fist: the palm's plane in 3-D (palm_facing) at least this square to the camera; the same hand
    # turned edge-on, the index up, is a `mute` that the image's outline alone (palm_min_aspect) passes where the
    # hand is turned only partly. Rows without depth (the CSV) pass. None: off.
    facing_min: float | None = 0.8

    def fits(self, feat: np.ndarray, labels: np.ndarray | list[str], palm_front: np.ndarray | None = None
             ) -> np.ndarray:
        """(n,) bool: each row's label is `other`, a user class, or a command whose shape the hand has. `feat`:
        kz42 or kz42+z rows (the depth check needs z); `palm_front` (n,) 1 palm towards the camera, 0 its back,
        -1 unknown (features.palm_faces_camera; None: all unknown)."""
        kz = np.asarray(feat, dtype=np.float64)
        lab = np.asarray(labels).astype(str)
        ok = finger_pattern_fits(kz, lab, self.palm_fingers)
        palm = lab == "open_palm"
        ok &= (lab != "victory") | (hand_up_cosine(kz) >= np.cos(np.radians(self.victory_max_deg)))
        ok &= ~palm | (thumb_across_palm(kz) <= self.thumb_across_max)
        ok &= ~palm | (thumb_to_middle_knuckle(kz) > self.thumb_middle_min_gap)
        ok &= ~palm | (thumb_tip_to_index_tip_over_pip(kz) >= self.palm_tip_pip_min)
        circled = _among(lab, CIRCLE_LABELS)
        ok &= ~circled | (thumb_index_gap(kz) > self.thumb_index_min_gap)
        ok &= ~_among(lab, OUTLINE_LABELS) | (palm_aspect(kz) >= self.palm_min_aspect)
        ok &= (lab != "victory") | (v_spread(kz) >= self.victory_min_spread)
        if self.victory_thumb_across_min is not None:
            ok &= (lab != "victory") | (thumb_across_palm(kz) >= self.victory_thumb_across_min)
        if self.facing_min is not None:
            ok &= ~turned_away(kz, lab, self.facing_min)
        if self.back_thumb_depth is not None and palm_front is not None:
            behind = np.nan_to_num(thumb_depth(kz), nan=-np.inf) > self.back_thumb_depth
            ok &= ~palm | ~((np.asarray(palm_front) == 0) & behind)
        return ok
