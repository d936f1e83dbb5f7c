"""Rejection rules the open-set protocol (openset.py) scores: when may a command read by the shape model act?

A rule is calibrated on the rows its model trained on (never on the rows it is scored on) and then says, for
each scored row, whether the command read may act; the commander's 0.6 floor applies before it in every case.

- `floor`: nothing more (today).
- `shape-rule`: what the pipeline's shape rule applies (shape_rules.CommandShapes, every check together);
  `shape-rule-2d` the same without the palm's depth (the rule as first shipped).
- `front`: an open palm or victory sign only with the palm towards the camera (MediaPipe's handedness and the
  knuckles' turn, features.palm_faces_camera: the photos only, a CSV row has no handedness).
- `geometry`: dataset.geometry_consistent on the predicted label: the finger pattern that command needs (open palm
  >= 3 fingers out, fist and thumbs <= 1, pointing the index and <= 1 other, victory index and middle and <= 1 of
  ring and little finger). `geometry-strict` (shape_rules.finger_pattern_fits): an open palm all four fingers out,
  pointing the index alone, victory no ring or little finger, fist and thumbs none; `geometry-strict3` the same
  with three fingers enough for an open palm.
- `maha:Q`: distance of the last hidden layer to the predicted shape's mean (shared covariance, Mahalanobis);
  accepted within the Q quantile of the training rows' distances of that shape.
- `knn:Q`: cosine distance of the last hidden layer to its 10th nearest training row of the predicted shape,
  accepted within the Q quantile of the training rows' own such distance.
- `upright:DEG`: victory only while wrist -> middle knuckle is within DEG of up (a V held sideways is HaGRID's and
  the CSV's `gun`, not a victory sign).
- `back-palm:Z`: `front-palm` where the depth agrees (the thumb tip Z palm lengths behind the knuckles).
- `v-spread:S`: victory only with the index and middle tips S palm widths apart (not two fingers together).
- `edge-on:W`: pointing and victory only with the palm at least W as wide as long in the image (`mute`).
- `facing:N`: pointing, victory and fist only with the palm's plane in 3-D at least N square to the camera
  (shape_rules.palm_facing, the photos' depth; a CSV row passes).
- `thumb-in:T`: an open palm with the thumb tip past T of the way from knuckle 5 to 17 is a `four`; `circle:C`: an
  open palm, victory or pointing hand with thumb and index tips within C palm widths is an `ok` or a pinch.
- `energy:Q`, `maxlogit:Q`: T·logsumexp(logits / T), the largest logit: accepted above the 1 - Q quantile of that
  shape's training rows.
- `classfloor:Q`: a floor per label at the 1 - Q quantile of the label probability of that label's training rows.
- `A+B`: both.

`synthetic_negatives` makes the issue's "synthetic perturbations of command shapes that break them": one finger of
a command hand swapped for the same finger of another hand in the other state (folded for extended or the
reverse), kept only where the new finger pattern fits no command's own (strict_geometry).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from offline import dataset as ds
from offline import shape_model as S
from services.vision_worker import features as F
from services.vision_worker import shape_rules as SR
from shared.vocabulary import COMMAND_SHAPE, GESTURES, OTHER

RULE_HELP = ("floor, shape-rule, shape-rule-2d, front, front-palm, back-palm:Z, facing:N, v-spread:S, geometry, "
             "geometry-strict, "
             "geometry-strict3, upright:DEG, thumb-in:T, thumb-near:T, v-thumb:T, tip-pip:R, "
             "circle:C, edge-on:W, maha:Q, knn:Q, "
             "energy:Q, "
             "maxlogit:Q, classfloor:Q, A+B (Q a quantile)")
NEGATIVES_HELP = "finger-swap[:SHARE] (one finger of a command hand folded or unfolded; SHARE of command rows)"



@dataclass
class Outputs:
    logits: np.ndarray  # (n, shapes)
    hidden: np.ndarray  # (n, h)
    feat: np.ndarray  # (n, 64)
    temperature: float
    label_probs: np.ndarray  # (n, labels): the model's output
    palm_front: np.ndarray  # (n,) int8: 1 palm towards the camera, 0 back of the hand, -1 unknown

    @classmethod
    def of(cls, logits: np.ndarray, hidden: np.ndarray, feat: np.ndarray, temperature: float,
           palm_front: np.ndarray | None = None) -> Outputs:
        z = logits.astype(np.float64) / temperature
        z -= z.max(axis=1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(axis=1, keepdims=True)
        front = np.full(len(logits), -1, dtype=np.int8) if palm_front is None else np.asarray(palm_front)
        return cls(logits, hidden, feat, temperature, S.combine_shapes(p, feat), front)


class Rule(Protocol):
    name: str

    def calibrate(self, train: Outputs, shape: np.ndarray) -> object: ...
    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray: ...


class Uncalibrated:
    """A rule that needs nothing from the training rows (the geometry of the hand, or none)."""

    def calibrate(self, train: Outputs, shape: np.ndarray) -> object:
        return None


def _pred_shape(pred: np.ndarray) -> np.ndarray:
    return np.array([S.SHAPES.index(COMMAND_SHAPE.get(p, "other")) for p in pred], dtype=np.int64)


class Floor(Uncalibrated):
    name = "floor"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        return np.ones(len(pred), dtype=bool)


def strict_geometry(kz42: np.ndarray, labels: np.ndarray, palm_fingers: int = 4) -> np.ndarray:
    """(n,) bool: the finger pattern is the command's own (shape_rules.finger_pattern_fits)."""
    return SR.finger_pattern_fits(kz42, labels, palm_fingers)


class Geometry(Uncalibrated):
    def __init__(self, strict: bool = False, palm_fingers: int = 4) -> None:
        self.strict, self.palm_fingers = strict, palm_fingers
        self.name = ("geometry-strict" + ("" if palm_fingers == 4 else str(palm_fingers))) if strict else "geometry"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        kz = out.feat[:, : F.N_FEATURES]
        return strict_geometry(kz, pred, self.palm_fingers) if self.strict else ds.geometry_consistent(kz, pred)


class Mahalanobis:
    def __init__(self, q: float) -> None:
        self.q = q
        self.name = f"maha:{q:g}"

    def calibrate(self, train: Outputs, shape: np.ndarray) -> object:
        h = train.hidden.astype(np.float64)
        means = np.zeros((len(S.SHAPES), h.shape[1]))
        centred = []
        for k in range(len(S.SHAPES)):
            sel = shape == k
            if sel.any():
                means[k] = h[sel].mean(axis=0)
                centred.append(h[sel] - means[k])
        c = np.concatenate(centred)
        cov = c.T @ c / max(1, len(c) - 1) + 1e-3 * np.eye(h.shape[1])
        prec = np.linalg.inv(cov)
        d = _maha(h, means[shape], prec)
        thr = np.array([np.quantile(d[shape == k], self.q) if (shape == k).any() else np.inf
                        for k in range(len(S.SHAPES))])
        return means, prec, thr

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        means, prec, thr = cast(tuple[np.ndarray, np.ndarray, np.ndarray], state)
        k = _pred_shape(pred)
        return _maha(out.hidden.astype(np.float64), means[k], prec) <= thr[k]


def _maha(h: np.ndarray, mu: np.ndarray, prec: np.ndarray) -> np.ndarray:
    d = h - mu
    return np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", d, prec, d), 0.0))


class Nearest:
    """Cosine distance of the last hidden layer to its K-th nearest training row of the predicted shape; accepted
    within the Q quantile of that distance for training rows of the shape (each against the others)."""

    K = 10
    CALIBRATION_ROWS = 2000

    def __init__(self, q: float) -> None:
        self.q = q
        self.name = f"knn:{q:g}"

    @staticmethod
    def _unit(h: np.ndarray) -> np.ndarray:
        h = h.astype(np.float32)
        return h / (np.linalg.norm(h, axis=1, keepdims=True) + 1e-6)

    def _kth(self, bank: np.ndarray, q: np.ndarray, skip_self: bool) -> np.ndarray:
        k = self.K + (1 if skip_self else 0)
        out = np.zeros(len(q), dtype=np.float32)
        for i in range(0, len(q), 512):
            sim = q[i : i + 512] @ bank.T
            k_eff = min(k, bank.shape[0])
            kth_sim = -np.partition(-sim, k_eff - 1, axis=1)[:, k_eff - 1]
            out[i : i + 512] = 1.0 - kth_sim
        return out

    def calibrate(self, train: Outputs, shape: np.ndarray) -> object:
        h = self._unit(train.hidden)
        rng = np.random.default_rng(0)
        banks, thr = [], np.full(len(S.SHAPES), np.inf)
        for k in range(len(S.SHAPES)):
            bank = h[shape == k]
            banks.append(bank)
            if len(bank) > self.K + 1:
                probe = bank[rng.choice(len(bank), min(len(bank), self.CALIBRATION_ROWS), replace=False)]
                thr[k] = float(np.quantile(self._kth(bank, probe, skip_self=True), self.q))
        return banks, thr

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        banks, thr = cast(tuple[list[np.ndarray], np.ndarray], state)
        h = self._unit(out.hidden)
        k = _pred_shape(pred)
        ok = np.ones(len(pred), dtype=bool)
        for s in np.unique(k):
            sel = (k == s) & (pred != OTHER)
            if sel.any() and len(banks[s]) > self.K:
                ok[sel] = self._kth(banks[s], h[sel], skip_self=False) <= thr[s]
        return ok


class Upright(Uncalibrated):
    """Victory only with the hand upright: wrist -> middle knuckle within DEG of up (a sideways V is a `gun`)."""

    def __init__(self, deg: float) -> None:
        self.deg = deg
        self.name = f"upright:{deg:g}"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        up = SR.hand_up_cosine(out.feat[:, : F.N_FEATURES])
        return (pred != "victory") | (up >= np.cos(np.radians(self.deg)))


class EdgeOn(Uncalibrated):
    """`edge-on:W`: a pointing hand or a V sign only with its palm at least W as wide (knuckle 5 to 17) as it is
    long (wrist to knuckle 9) in the image: a hand seen edge-on with the index up is HaGRID's `mute` (a finger at
    the lips)."""

    LABELS = ("victory", "pointing_up", "point_left_user", "point_right_user")

    def __init__(self, limit: float) -> None:
        self.limit = limit
        self.name = f"edge-on:{limit:g}"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        return ~np.isin(pred, self.LABELS) | (SR.palm_aspect(out.feat[:, : F.N_FEATURES]) >= self.limit)


class Facing(Uncalibrated):
    """`facing:N`: pointing, victory and fist only with the palm's plane in 3-D at least N square to the camera
    (shape_rules.palm_facing): a hand turned edge-on with the index up is HaGRID's `mute`. A row without depth (the
    CSV) passes."""

    def __init__(self, limit: float) -> None:
        self.limit = limit
        self.name = f"facing:{limit:g}"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        return ~SR.turned_away(out.feat, pred, self.limit)


class BackOfPalm(Uncalibrated):
    """`back-palm:Z`: an open palm is refused where MediaPipe's handedness and the knuckles' turn say the back of the
    hand faces the camera (features.palm_faces_camera) and its depth agrees: the thumb tip more than Z palm lengths
    behind the knuckles (shape_rules.thumb_depth). The handedness alone misjudges 7 % of HaGRID's stop photos."""

    def __init__(self, limit: float) -> None:
        self.limit = limit
        self.name = f"back-palm:{limit:g}"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        back = (out.palm_front == 0) & (np.nan_to_num(SR.thumb_depth(out.feat), nan=-np.inf) > self.limit)
        return (pred != "open_palm") | ~back


class VSpread(Uncalibrated):
    """`v-spread:S`: victory only with the index and middle finger tips at least S palm widths apart: two fingers
    held together (HaGRID's `none` hands, a `two_up`) are no V."""

    def __init__(self, limit: float) -> None:
        self.limit = limit
        self.name = f"v-spread:{limit:g}"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        return (pred != "victory") | (SR.v_spread(out.feat[:, : F.N_FEATURES]) >= self.limit)


class ThumbTip(Uncalibrated):
    """Where the thumb tip lies decides two look-alikes of commands. `thumb-in:T`: an open palm whose thumb tip lies
    more than T of the way from knuckle 5 to knuckle 17 is a `four` (the thumb folded across the palm; the same
    measure as train.synthetic_four); `thumb-near:T`: the same when the thumb tip lies within T palm widths of the
    middle finger's knuckle (9). `circle:C`: an open palm, victory or pointing hand whose thumb tip is within C
    palm widths (knuckle 5 to 17) of the index tip is an `ok` or a pinch."""

    PALM_LIKE = frozenset({"open_palm", "victory", "pointing_up", "point_left_user", "point_right_user"})

    def __init__(self, kind: str, limit: float) -> None:
        self.kind, self.limit = kind, limit
        self.name = f"{kind}:{limit:g}"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        kz = out.feat[:, : F.N_FEATURES]
        if self.kind == "thumb-in":
            return (pred != "open_palm") | (SR.thumb_across_palm(kz) <= self.limit)
        if self.kind == "tip-pip":
            return (pred != "open_palm") | (SR.thumb_tip_to_index_tip_over_pip(kz) >= self.limit)
        if self.kind == "v-thumb":
            return (pred != "victory") | (SR.thumb_across_palm(kz) >= self.limit)
        if self.kind == "thumb-near":
            return (pred != "open_palm") | (SR.thumb_to_middle_knuckle(kz) > self.limit)
        return ~np.isin(pred, list(self.PALM_LIKE)) | (SR.thumb_index_gap(kz) > self.limit)


class LogitScore:
    """energy (T·logsumexp(logits/T)) or the largest logit, floored per shape at a quantile of its training rows."""

    def __init__(self, kind: str, q: float) -> None:
        self.kind, self.q = kind, q
        self.name = f"{kind}:{q:g}"

    def _score(self, out: Outputs) -> np.ndarray:
        z = out.logits.astype(np.float64)
        if self.kind == "maxlogit":
            return z.max(axis=1)
        t = out.temperature
        m = z.max(axis=1, keepdims=True)
        return (t * np.log(np.exp((z - m) / t).sum(axis=1)) + m[:, 0])

    def calibrate(self, train: Outputs, shape: np.ndarray) -> object:
        s = self._score(train)
        return np.array([np.quantile(s[shape == k], 1 - self.q) if (shape == k).any() else -np.inf
                         for k in range(len(S.SHAPES))])

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        thr = np.asarray(state)
        return self._score(out) >= thr[_pred_shape(pred)]


class ClassFloor:
    def __init__(self, q: float) -> None:
        self.q = q
        self.name = f"classfloor:{q:g}"

    def calibrate(self, train: Outputs, shape: np.ndarray) -> object:
        p = train.label_probs
        pred = p.argmax(axis=1)
        best = p.max(axis=1)
        return np.array([np.quantile(best[pred == i], 1 - self.q) if (pred == i).any() else 0.0
                         for i in range(len(GESTURES))])

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        idx = np.array([GESTURES.index(p) for p in pred])
        return out.label_probs.max(axis=1) >= np.asarray(state)[idx]


class FrontOnly(Uncalibrated):
    """`front`: an open palm or a victory sign counts only with the palm towards the camera (the pipeline's
    back-of-hand rule, features.palm_faces_camera, which it applies to victory alone); `front-palm` the open palm
    alone (its back is HaGRID's `stop_inverted`). Unknown (no handedness, a CSV row) passes."""

    def __init__(self, labels: tuple[str, ...] = ("open_palm", "victory")) -> None:
        self.labels = labels
        self.name = "front" if len(labels) > 1 else "front-palm"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        return ~np.isin(pred, self.labels) | (out.palm_front != 0)


class LiveShapeRule(Uncalibrated):
    """shape_rules.CommandShapes with its defaults: the composition the pipeline applies (PipelineSpec.shape_rule).
    `shape-rule-2d` is the same without the palm's depth (no `facing`, the back of a hand by the thumb's depth past
    -0.05 palm lengths): the rule as first shipped, for comparison."""

    def __init__(self, flat: bool = False) -> None:
        self.shapes = SR.CommandShapes(facing_min=None, back_thumb_depth=-0.05) if flat else SR.CommandShapes()
        self.name = "shape-rule-2d" if flat else "shape-rule"

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        return self.shapes.fits(out.feat, pred, out.palm_front)


class Both:
    def __init__(self, a: Rule, b: Rule) -> None:
        self.a, self.b = a, b
        self.name = f"{a.name}+{b.name}"

    def calibrate(self, train: Outputs, shape: np.ndarray) -> object:
        return self.a.calibrate(train, shape), self.b.calibrate(train, shape)

    def accept(self, state: object, out: Outputs, pred: np.ndarray) -> np.ndarray:
        sa, sb = cast(tuple[object, object], state)
        return self.a.accept(sa, out, pred) & self.b.accept(sb, out, pred)


def parse_rule(text: str) -> Rule:
    parts = [p.strip() for p in text.split("+")]
    rules = [_one_rule(p) for p in parts]
    out = rules[0]
    for r in rules[1:]:
        out = Both(out, r)
    return out


def _one_rule(text: str) -> Rule:
    name, _, arg = text.partition(":")
    if name == "floor" and not arg:
        return Floor()
    if name in ("shape-rule", "shape-rule-2d") and not arg:
        return LiveShapeRule(flat=name.endswith("2d"))
    if name == "front" and not arg:
        return FrontOnly()
    if name == "front-palm" and not arg:
        return FrontOnly(("open_palm",))
    if name in ("geometry", "geometry-strict", "geometry-strict3") and not arg:
        return Geometry(strict=name != "geometry", palm_fingers=3 if name.endswith("3") else 4)
    if name in ("thumb-in", "thumb-near", "v-thumb", "tip-pip", "circle", "edge-on", "v-spread", "back-palm",
                "facing"):
        try:
            limit = float(arg)
        except ValueError as exc:
            raise ValueError(f"rule {text!r}: {name} needs a number, e.g. {name}:0.3") from exc
        if name == "edge-on":
            return EdgeOn(limit)
        if name == "facing":
            return Facing(limit)
        if name == "v-spread":
            return VSpread(limit)
        return BackOfPalm(limit) if name == "back-palm" else ThumbTip(name, limit)
    if name == "upright":
        return Upright(_bounded(text, arg, 180.0, "upright needs degrees in (0, 180], e.g. upright:60"))
    if name in ("maha", "energy", "maxlogit", "classfloor", "knn"):
        q = _bounded(text, arg, 1.0, f"{name} needs a quantile in (0, 1], e.g. {name}:0.99")
        if name == "maha":
            return Mahalanobis(q)
        if name == "knn":
            return Nearest(q)
        if name == "classfloor":
            return ClassFloor(q)
        return LogitScore(name, q)
    raise ValueError(f"unknown rule {text!r}; rules: {RULE_HELP}")


def _bounded(text: str, arg: str, top: float, need: str) -> float:
    """The rule's number, in (0, top]; else the rule is refused, saying what it needs."""
    try:
        value = float(arg)
    except ValueError:
        value = -1.0
    if not 0.0 < value <= top:
        raise ValueError(f"rule {text!r}: {need}")
    return value


# -- synthetic negatives ----------------------------------------------------------------------------------------

_CHAINS = ((5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16), (17, 18, 19, 20))


def check_negatives(text: str) -> float:
    name, _, arg = text.partition(":")
    if name != "finger-swap":
        raise ValueError(f"unknown negatives {text!r}; {NEGATIVES_HELP}")
    share = float(arg) if arg else 0.5
    if not 0.0 < share <= 1.0:
        raise ValueError(f"negatives {text!r}: the share must be in (0, 1]")
    return share


def _frame(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per hand (n, 21, 2): the palm frame's up axis u (wrist -> middle knuckle), side axis v (towards the index
    knuckle, so a left hand's frame is the mirror of a right hand's) and its scale."""
    a = p[:, 9] - p[:, 0]
    scale = np.linalg.norm(a, axis=1, keepdims=True) + S.EPS
    u = a / scale
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)
    side = np.sign(((p[:, 5] - p[:, 17]) * v).sum(axis=1, keepdims=True) + S.EPS)
    return u, v * side, scale


def synthetic_negatives(feat: np.ndarray, shape: np.ndarray, rng: np.random.Generator,
                        spec: str) -> tuple[np.ndarray, np.ndarray]:
    """(kz42+z rows without depth, index of the command row each was made from): one finger of a command hand
    replaced by the same finger of another command hand where that finger is in the other state; kept where no
    command's own finger pattern (strict_geometry) fits the result."""
    share = check_negatives(spec)
    cmd = np.nonzero(shape != S.SHAPES.index("other"))[0]
    take = cmd[rng.random(len(cmd)) < share]
    if len(take) == 0:
        return np.zeros((0, F.N_INPUT), dtype=np.float32), np.zeros(0, dtype=np.int64)
    pts = feat[:, : F.N_FEATURES].astype(np.float64).reshape(-1, 21, 2)
    ext = SR.fingers_extended(feat[:, : F.N_FEATURES])
    finger = rng.integers(0, 4, len(take))
    out = pts[take].copy()
    u, v, sc = _frame(out)
    for f in range(4):
        rows = np.nonzero(finger == f)[0]
        if len(rows) == 0:
            continue
        for want in (True, False):
            # The donor's finger is in the state the taker's is not.
            r = rows[ext[take[rows], f] != want]
            donors = cmd[ext[cmd, f] == want]
            if len(r) == 0 or len(donors) == 0:
                continue
            d = donors[rng.integers(0, len(donors), len(r))]
            dp = pts[d]
            du, dv, dsc = _frame(dp)
            chain = list(_CHAINS[f])
            rel = dp[:, chain] - dp[:, chain[:1]]
            # The donor's finger in its palm frame (units of its palm length), then placed on the taker's knuckle.
            cu = (rel * du[:, None]).sum(axis=2) / dsc
            cv = (rel * dv[:, None]).sum(axis=2) / dsc
            base = out[r][:, chain[:1]]
            out[r[:, None], chain] = base + (cu[..., None] * u[r][:, None] + cv[..., None] * v[r][:, None]) * sc[r][
                :, None]
    kz = F.normalize_kz42(out.reshape(len(out), -1))
    fits_command = np.zeros(len(kz), dtype=bool)
    for lab in ("open_palm", "fist", "thumbs_up", "pointing_up", "victory"):
        fits_command |= strict_geometry(kz, np.full(len(kz), lab))
    keep = ~fits_command
    return F.pad_to_input(kz[keep]), take[keep]
