"""Train the appearance classifier (appearance.py): a small CNN that reads a gesture from a hand crop only a few
pixels tall, for hands beyond MediaPipe's reach (about 28 px at 5 m, 14 px at 10 m, 9 px at 15 m).

Data (the honesty rules of dataset.py): only the `photos/` crops whose 12-hex content-hash prefix is listed in
models/gesture_train_photos.txt (the landmark model's train part). The other ~2,989 photos are the held-out set that
bench/appearance_range.py scores; `photos_wide/` and `scenes/` never train it. A further 10 % of the train ids
(by hash) is kept out of the gradient steps: it picks the epoch and fits the temperature.

Range simulation (synth_crop, shared with the bench so both make crops the same way): the photos are tight hand
boxes (median 71×108 px) with no surroundings, so the context band of the window is made of the crop's own edge
pixels (BORDER_REPLICATE; AppearanceClassifier's default fill="replicate" does the same at run time). Per sample:
the box is moved by up to ±15 % of its size and scaled ±10 % (a detector's localisation error), the window
(context × the moved box's longer side) is cut out rotated by up to ±15°, flipped half the time (left and right
hands), its brightness and contrast jittered, then shrunk (INTER_AREA) so the *true* hand box is h px tall, h drawn
log-uniform from 5–48 px (`--hand-px`; a fist at 15 m is under 5 px: too small to read, taught so it comes out
unsure), JPEG encoded at quality 70 and decoded (as the drone's frames are), and resized to the model input.

Model: conv3×3-BN-ReLU stages with 2×2 max pooling, global average pooling and a linear layer; class-weighted
cross-entropy (inverse class frequency ^ 0.5: HaGRID's `other` is half the photos), AdamW with a one-cycle rate.
The ONNX graph is built with onnx.helper (BN folded into the convolutions): input "image" [N, 3, S, S] RGB in [0, 1],
output "probs" = softmax(logits / T), T fitted on the validation part (temperature scaling).

Outputs (--out, default models/): appearance_classifier.onnx, appearance_labels.json, appearance_model_card.json.
torch is imported inside the functions that train, export and check the model, never at import; synth_crop and
load_photos need numpy and OpenCV alone (the bench uses them).
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from offline import dataset as ds
from offline.dataset import PHOTOS_REL, TRAIN_PHOTOS_FILE, file_sha256, resolve_data_dir
from services.vision_worker.appearance import (
    APPEARANCE_INPUT,
    APPEARANCE_LABELS,
    CONTEXT,
    INPUT_NAME,
    LABELS_FILE,
    MODEL_FILE,
    OUTPUT_NAME,
    resize_to_input,
)
from shared.vocabulary import OTHER

if TYPE_CHECKING:  # for annotations only: torch is imported at run time, inside the functions that use it
    import torch

CARD_FILE = "appearance_model_card.json"
JPEG_QUALITY = ds.RANGE_JPEG_QUALITY
# Normalisation inside the graph: x' = (x - MEAN) / STD, x in [0, 1].
MEAN, STD = 0.5, 0.25


@dataclass(frozen=True)
class AppearanceConfig:
    seed: int = 1234
    epochs: int = 30
    batch_size: int = 128
    lr: float = 4e-3
    weight_decay: float = 5e-4
    input_size: int = APPEARANCE_INPUT
    context: float = CONTEXT
    # Channels per stage; each stage is `convs_per_stage` conv3×3-BN-ReLU, then 2×2 max pooling (not after the last).
    channels: tuple[int, ...] = (24, 32, 64, 96)
    convs_per_stage: tuple[int, ...] = (1, 2, 2, 1)
    dropout: float = 0.2
    hand_px_min: float = 5.0
    hand_px_max: float = 48.0
    shift: float = 0.15
    box_scale: float = 0.10
    rotation_deg: float = 15.0
    brightness: float = 0.25
    contrast: float = 0.25
    class_weight_power: float = 0.5
    val_percent: int = 10
    val_copies: int = 3
    # Test-time mirror averaging inside the ONNX graph (twice the compute, still well under 1 ms): a left and a right
    # hand are the same gesture, and averaging the two views lowers confident mistakes (measured on scenes, r1).
    flip_tta: bool = True
    labels: tuple[str, ...] = field(default=APPEARANCE_LABELS)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# -- data --------------------------------------------------------------------------------------------------------


@dataclass
class PhotoSet:
    images: list[np.ndarray]  # BGR uint8 tight crops
    label: np.ndarray  # (n,) int index into the labels
    hagrid: np.ndarray  # (n,) str HaGRID class folder
    photo_id: np.ndarray  # (n,) str 12-hex content-hash prefix


def read_train_ids(path: Path) -> set[str]:
    if not path.is_file():
        raise ds.DataError(f"{path} not found: it lists the photos the models may train on (written by skyhand train)")
    ids = {line.strip() for line in path.read_text(encoding="utf-8").splitlines() if line.strip()}
    if not ids:
        raise ds.DataError(f"{path} is empty")
    return ids


def load_photos(photos_dir: Path, train_ids: set[str], part: str, labels: Sequence[str] = APPEARANCE_LABELS,
                progress: bool = False) -> PhotoSet:
    """Decoded photos of one part: 'train' = ids listed in train_ids, 'heldout' = every other photo."""
    from tqdm import tqdm

    if part not in ("train", "heldout"):
        raise ValueError(f"part must be 'train' or 'heldout', got {part!r}")
    index = {c: i for i, c in enumerate(labels)}
    images, lab, hag, ids = [], [], [], []
    for ph in tqdm(ds.list_photos(photos_dir), desc=f"photos ({part})", unit="photo", disable=not progress,
                   file=sys.stderr):
        data = ph.path.read_bytes()
        pid = ds.content_hash(data)[:12]
        if (pid in train_ids) != (part == "train"):
            continue
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ds.DataError(f"{ph.path} is not a readable image")
        images.append(img)
        lab.append(index[ph.label])
        hag.append(ph.hagrid_class)
        ids.append(pid)
    if not images:
        raise ds.DataError(f"no {part} photos in {photos_dir} (does {TRAIN_PHOTOS_FILE} belong to this data?)")
    return PhotoSet(images, np.array(lab, dtype=np.int64), np.array(hag), np.array(ids))


# -- range simulation ---------------------------------------------------------------------------------------------


def synth_crop(
    bgr: np.ndarray,
    hand_px: float,
    *,
    context: float = CONTEXT,
    size: int = APPEARANCE_INPUT,
    rotation_deg: float = 0.0,
    flip: bool = False,
    shift: tuple[float, float] = (0.0, 0.0),
    box_scale: float = 1.0,
    brightness: float = 0.0,
    contrast: float = 1.0,
    jpeg_quality: int | None = JPEG_QUALITY,
) -> np.ndarray:
    """A tight hand crop (BGR) as the classifier would see it at range: uint8 RGB (size, size, 3).

    The crop is the true box. shift (fractions of the box's width, height) and box_scale move and resize the box a
    detector would report; the window is context × that box's longer side, centred on it, with the crop's edge
    pixels replicated beyond the crop. The whole is scaled so the true box is hand_px tall (INTER_AREA), JPEG'd,
    and resized to size (appearance.resize_to_input, as at run time)."""
    if flip:
        bgr = bgr[:, ::-1]
    h0, w0 = bgr.shape[:2]
    bw, bh = w0 * box_scale, h0 * box_scale
    cx, cy = w0 / 2 + shift[0] * w0, h0 / 2 + shift[1] * h0
    side0 = context * max(bw, bh)  # window side in photo pixels
    s = hand_px / h0  # photo → frame scale
    side1 = max(1, round(side0 * s))  # window side in frame pixels
    # One affine warp at the photo's own resolution (rotation about the moved box centre; scale 1, or the upscale
    # when the hand is to be larger than in the photo), so the shrink to the frame size below is a pure INTER_AREA
    # average, like the range frame's resize (a warp that shrinks samples and aliases).
    work = max(side1, round(side0))
    k = work / side0
    m = cv2.getRotationMatrix2D((cx, cy), rotation_deg, k)
    m[0, 2] += work / 2 - cx
    m[1, 2] += work / 2 - cy
    win = cv2.warpAffine(np.ascontiguousarray(bgr), m, (work, work), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    if brightness or contrast != 1.0:
        f = win.astype(np.float32)
        mean = f.mean()
        f = (f - mean) * contrast + mean + brightness * 255.0
        win = np.clip(f, 0, 255).astype(np.uint8)
    if work != side1:
        win = cv2.resize(win, (side1, side1), interpolation=cv2.INTER_AREA)
    if jpeg_quality is not None:
        win = ds.jpeg_roundtrip(win, jpeg_quality)
    return cv2.cvtColor(resize_to_input(win, size), cv2.COLOR_BGR2RGB)


def random_crop(bgr: np.ndarray, cfg: AppearanceConfig, rng: np.random.Generator) -> np.ndarray:
    """synth_crop with the training augmentation drawn from cfg."""
    hand_px = math.exp(rng.uniform(math.log(cfg.hand_px_min), math.log(cfg.hand_px_max)))
    return synth_crop(
        bgr,
        hand_px,
        context=cfg.context,
        size=cfg.input_size,
        rotation_deg=float(rng.uniform(-cfg.rotation_deg, cfg.rotation_deg)),
        flip=bool(rng.random() < 0.5),
        shift=(float(rng.uniform(-cfg.shift, cfg.shift)), float(rng.uniform(-cfg.shift, cfg.shift))),
        box_scale=float(1 + rng.uniform(-cfg.box_scale, cfg.box_scale)),
        brightness=float(rng.uniform(-cfg.brightness, cfg.brightness)),
        contrast=float(1 + rng.uniform(-cfg.contrast, cfg.contrast)),
    )


def make_batch(images: Sequence[np.ndarray], cfg: AppearanceConfig, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, S, S) float32 in [0, 1] of fresh random crops."""
    crops = np.stack([random_crop(im, cfg, rng) for im in images])
    return crops.transpose(0, 3, 1, 2).astype(np.float32) / 255.0


# -- model -------------------------------------------------------------------------------------------------------


def build_model(cfg: AppearanceConfig) -> torch.nn.Module:
    from torch import nn

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            layers: list[nn.Module] = []
            c_in = 3
            for stage, (c, n) in enumerate(zip(cfg.channels, cfg.convs_per_stage, strict=True)):
                for _ in range(n):
                    layers += [nn.Conv2d(c_in, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU()]
                    c_in = c
                if stage < len(cfg.channels) - 1:
                    layers.append(nn.MaxPool2d(2))
            self.features = nn.Sequential(*layers)
            self.drop = nn.Dropout(cfg.dropout)
            self.head = nn.Linear(c_in, len(cfg.labels))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            x = (x - MEAN) / STD
            x = self.features(x).mean(dim=(2, 3))
            return self.head(self.drop(x))

    return Net()


def logits(model: torch.nn.Module, x: torch.Tensor, cfg: AppearanceConfig) -> torch.Tensor:
    """The logits the exported graph uses: with flip_tta the mean over the crop and its mirror image."""
    if not cfg.flip_tta:
        return model(x)
    return (model(x) + model(x.flip(3))) / 2


def export_onnx(model: torch.nn.Module, temperature: float, cfg: AppearanceConfig, path: Path) -> bytes:
    """The trained network as an ONNX graph built node by node (BN folded into each conv), opset 17."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    net: Any = model.eval()  # build_model's network: its `features` and `head` are read below
    inits: list = []
    nodes: list = []

    def const(name: str, arr: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.asarray(arr, dtype=np.float32), name))
        return name

    nodes.append(helper.make_node("Sub", [INPUT_NAME, const("mean", np.array(MEAN))], ["x_c"]))
    nodes.append(helper.make_node("Div", ["x_c", const("std", np.array(STD))], ["x0"]))
    cur = "x0"
    if cfg.flip_tta:
        # The mirrored crop goes through the same network in the same batch: [x; flip(x)] on the batch axis.
        big = np.iinfo(np.int64).max
        inits += [numpy_helper.from_array(np.array([-1], dtype=np.int64), "flip_start"),
                  numpy_helper.from_array(np.array([-big], dtype=np.int64), "flip_end"),
                  numpy_helper.from_array(np.array([3], dtype=np.int64), "flip_axis"),
                  numpy_helper.from_array(np.array([-1], dtype=np.int64), "flip_step")]
        nodes.append(helper.make_node("Slice", ["x0", "flip_start", "flip_end", "flip_axis", "flip_step"], ["x_flip"]))
        nodes.append(helper.make_node("Concat", ["x0", "x_flip"], ["x_both"], axis=0))
        cur = "x_both"
    cur = _conv_stages(list(net.features), cur, const, nodes)
    nodes.append(helper.make_node("GlobalAveragePool", [cur], ["gap"]))
    nodes.append(helper.make_node("Flatten", ["gap"], ["feat"], axis=1))
    if cfg.flip_tta:
        # Mean of the two halves' pooled features = mean of their logits (the head is linear).
        c_last = net.head.in_features
        inits.append(numpy_helper.from_array(np.array([2, -1, c_last], dtype=np.int64), "pair_shape"))
        nodes.append(helper.make_node("Reshape", ["feat", "pair_shape"], ["feat_pair"]))
        nodes.append(helper.make_node("ReduceMean", ["feat_pair"], ["feat_mean"], axes=[0], keepdims=0))
        feat = "feat_mean"
    else:
        feat = "feat"
    hw = net.head.weight.detach().numpy()
    hb = net.head.bias.detach().numpy()
    # Temperature folded into the head: softmax(logits / T) = softmax(x @ (W / T)ᵀ + b / T).
    head_w, head_b = const("head_w", hw / temperature), const("head_b", hb / temperature)
    nodes.append(helper.make_node("Gemm", [feat, head_w, head_b], ["logits_t"], transB=1))
    nodes.append(helper.make_node("Softmax", ["logits_t"], [OUTPUT_NAME], axis=1))
    s = cfg.input_size
    graph = helper.make_graph(
        nodes, "skyhand_appearance",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["N", 3, s, s])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", len(cfg.labels)])],
        inits,
    )
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="skyhand")
    onnx_model.ir_version = 8
    onnx_model.doc_string = (f"Skyhand appearance classifier: RGB [0,1] {s}x{s} hand window (context {cfg.context}) "
                             f"-> softmax(logits/{temperature:.4f}) over {list(cfg.labels)}")
    onnx.checker.check_model(onnx_model, full_check=True)
    data = onnx_model.SerializeToString(deterministic=True)
    path.write_bytes(data)
    return data


def _conv_stages(mods: list[Any], cur: str, const: Callable[[str, np.ndarray], str], nodes: list) -> str:
    """The network's conv-BN-ReLU and max-pool layers after `cur`, BN folded into each conv; returns the last output."""
    from onnx import helper
    from torch import nn

    i = 0
    k = 0
    while i < len(mods):
        m = mods[i]
        if isinstance(m, nn.Conv2d):
            bn = mods[i + 1]
            assert isinstance(bn, nn.BatchNorm2d) and bn.running_var is not None and bn.running_mean is not None
            w = m.weight.detach().numpy().astype(np.float64)
            g = (bn.weight / (bn.running_var + bn.eps).sqrt()).detach().numpy().astype(np.float64)
            b = bn.bias.detach().numpy() - bn.running_mean.detach().numpy() * g
            wn, bname = const(f"conv{k}_w", w * g[:, None, None, None]), const(f"conv{k}_b", b)
            nodes.append(helper.make_node("Conv", [cur, wn, bname], [f"conv{k}"], kernel_shape=[3, 3],
                                          pads=[1, 1, 1, 1]))
            nodes.append(helper.make_node("Relu", [f"conv{k}"], [f"relu{k}"]))
            cur = f"relu{k}"
            k += 1
            i += 3
        elif isinstance(m, nn.MaxPool2d):
            nodes.append(helper.make_node("MaxPool", [cur], [f"pool{k}"], kernel_shape=[2, 2], strides=[2, 2]))
            cur = f"pool{k}"
            i += 1
        else:
            raise TypeError(f"unexpected layer {m}")
    return cur


# -- training ----------------------------------------------------------------------------------------------------


def fit_temperature(logits: np.ndarray, y: np.ndarray) -> float:
    """T minimising the negative log-likelihood of softmax(logits / T) (golden-section search on log T)."""
    def nll(log_t: float) -> float:
        z = logits / math.exp(log_t)
        z = z - z.max(axis=1, keepdims=True)
        lp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
        return float(-lp[np.arange(len(y)), y].mean())

    lo, hi = math.log(0.2), math.log(10.0)
    gr = (math.sqrt(5) - 1) / 2
    a, b = hi - gr * (hi - lo), lo + gr * (hi - lo)
    for _ in range(60):
        if nll(a) < nll(b):
            hi = b
        else:
            lo = a
        a, b = hi - gr * (hi - lo), lo + gr * (hi - lo)
    return math.exp((lo + hi) / 2)


def softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


def ece(probs: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    conf = probs.max(axis=1)
    right = probs.argmax(axis=1) == y
    edges = np.linspace(0, 1, bins + 1)
    total = 0.0
    for lo, hi in itertools.pairwise(edges):
        sel = (conf > lo) & (conf <= hi)
        if sel.any():
            total += sel.mean() * abs(conf[sel].mean() - right[sel].mean())
    return float(total)


def val_scores(probs: np.ndarray, y: np.ndarray, hand_px: np.ndarray, labels: Sequence[str]) -> dict:
    """Accuracy and false-action rate (a command other than the true one) on the validation crops."""
    other = labels.index(OTHER)
    pred = probs.argmax(axis=1)
    conf = probs.max(axis=1)
    out: dict = {"n": len(y), "ece": round(ece(probs, y), 4)}
    for floor in (0.0, 0.6, 0.8):
        p = np.where(conf >= floor, pred, other)
        right = (p == y)
        false_act = (p != other) & (p != y)
        out[f"floor{floor}"] = {"accuracy": round(float(right.mean()), 4),
                                "false_action_rate": round(float(false_act.mean()), 4)}
    bands = ((5, 8), (8, 12), (12, 18), (18, 28), (28, 49), (49, 80), (80, 161))
    out["accuracy_by_hand_px"] = {
        f"{lo}-{hi}": round(float((pred[(hand_px >= lo) & (hand_px < hi)] == y[(hand_px >= lo) & (hand_px < hi)])
                                  .mean()), 4)
        for lo, hi in bands if ((hand_px >= lo) & (hand_px < hi)).any()
    }
    return out


def validation_crops(photos: PhotoSet, va_idx: np.ndarray, cfg: AppearanceConfig) -> tuple[np.ndarray, np.ndarray,
                                                                                             np.ndarray]:
    """Fixed validation crops, drawn once: cfg.val_copies random range crops of each validation photo, as
    (n, 3, S, S) float32 images in [0, 1], their labels and their hand heights in pixels."""
    vrng = np.random.default_rng(cfg.seed + 1)
    v_images = [photos.images[i] for i in va_idx for _ in range(cfg.val_copies)]
    v_y = np.repeat(photos.label[va_idx], cfg.val_copies)
    v_px = np.exp(vrng.uniform(math.log(cfg.hand_px_min), math.log(cfg.hand_px_max), len(v_images)))
    v_x = np.stack([
        synth_crop(im, px, context=cfg.context, size=cfg.input_size, rotation_deg=float(vrng.uniform(-10, 10)),
                   flip=bool(vrng.random() < 0.5),
                   shift=(float(vrng.uniform(-cfg.shift, cfg.shift)), float(vrng.uniform(-cfg.shift, cfg.shift))))
        for im, px in zip(v_images, v_px, strict=True)
    ]).transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    return v_x, v_y, v_px


def train(photos: PhotoSet, cfg: AppearanceConfig, progress: bool = True) -> tuple[torch.nn.Module, float, dict]:
    """Train on the photos not held for validation; returns (model, temperature, validation report)."""
    import torch
    from tqdm import tqdm

    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    # Hex digits 8-11 of the id: digits 0-7 already decided train/held-out (dataset.photo_split), so they are biased.
    is_val = np.array([int(h[8:12], 16) % 100 < cfg.val_percent for h in photos.photo_id])
    tr_idx, va_idx = np.nonzero(~is_val)[0], np.nonzero(is_val)[0]
    n_cls = len(cfg.labels)
    counts = np.bincount(photos.label[tr_idx], minlength=n_cls).astype(np.float64)
    weights = (counts.sum() / np.maximum(counts, 1)) ** cfg.class_weight_power
    weights = weights / (weights * counts).sum() * counts.sum()
    v_x, v_y, v_px = validation_crops(photos, va_idx, cfg)
    v_xt = torch.from_numpy(v_x)

    model = build_model(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(tr_idx) / cfg.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps_per_epoch,
                                                pct_start=0.2)
    loss_fn = torch.nn.CrossEntropyLoss(weight=torch.tensor(weights, dtype=torch.float32))

    def val_logits() -> np.ndarray:
        model.eval()
        with torch.no_grad():
            out = torch.cat([logits(model, v_xt[i : i + 512], cfg) for i in range(0, len(v_xt), 512)]).numpy()
        model.train()
        return out

    best: tuple[float, dict, int] | None = None
    history = []
    bar = tqdm(total=cfg.epochs * steps_per_epoch, desc="appearance training", unit="step", disable=not progress,
               file=sys.stderr)
    for epoch in range(cfg.epochs):
        order = rng.permutation(tr_idx)
        total, seen = 0.0, 0
        for b in range(steps_per_epoch):
            idx = order[b * cfg.batch_size : (b + 1) * cfg.batch_size]
            x = torch.from_numpy(make_batch([photos.images[i] for i in idx], cfg, rng))
            y = torch.from_numpy(photos.label[idx])
            loss = loss_fn(model(x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
            seen += len(idx)
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{total / seen:.3f}")
        lg = val_logits()
        vacc = float((lg.argmax(axis=1) == v_y).mean())
        vloss = float(torch.nn.functional.cross_entropy(torch.from_numpy(lg), torch.from_numpy(v_y)))
        history.append({"epoch": epoch + 1, "train_loss": round(total / seen, 4), "val_accuracy": round(vacc, 4),
                        "val_nll": round(vloss, 4)})
        if not progress:
            _log(f"epoch {epoch + 1}: train loss {total / seen:.3f}  val acc {vacc:.3f}  val nll {vloss:.3f}")
        if best is None or vloss < best[0]:
            best = (vloss, {k: v.clone() for k, v in model.state_dict().items()}, epoch + 1)
    bar.close()
    assert best is not None
    model.load_state_dict(best[1])
    lg = val_logits()
    temperature = fit_temperature(lg, v_y)
    report = {
        "best_epoch": best[2],
        "history": history,
        "temperature": round(temperature, 4),
        "uncalibrated": val_scores(softmax(lg), v_y, v_px, cfg.labels),
        "calibrated": val_scores(softmax(lg / temperature), v_y, v_px, cfg.labels),
        "n_train_photos": len(tr_idx),
        "n_val_photos": len(va_idx),
        "val_crops": len(v_y),
        "class_weights": {c: round(float(w), 4) for c, w in zip(cfg.labels, weights, strict=True)},
        "train_counts": {c: int(n) for c, n in zip(cfg.labels, counts, strict=True)},
    }
    return model.eval(), temperature, report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train_appearance", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="shared data folder (default: SKYHAND_DATA, else ../shared/data)")
    p.add_argument("--out", type=Path, default=None, help="where the model files go (default: models/)")
    p.add_argument("--train-list", type=Path, default=None,
                   help=f"ids the model may train on (default: models/{TRAIN_PHOTOS_FILE})")
    p.add_argument("--epochs", type=int, default=AppearanceConfig.epochs)
    p.add_argument("--seed", type=int, default=AppearanceConfig.seed)
    p.add_argument("--input-size", type=int, default=AppearanceConfig.input_size)
    p.add_argument("--context", type=float, default=AppearanceConfig.context)
    p.add_argument("--channels", default=",".join(map(str, AppearanceConfig.channels)),
                   help="channels per stage, e.g. 24,32,64,96")
    p.add_argument("--shift", type=float, default=AppearanceConfig.shift,
                   help="box centre jitter, a fraction of the box side (boxes from a tracker are off by more)")
    p.add_argument("--box-scale", type=float, default=AppearanceConfig.box_scale,
                   help="box size jitter, a fraction of the box side")
    p.add_argument("--hand-px", default=f"{AppearanceConfig.hand_px_min:g},{AppearanceConfig.hand_px_max:g}",
                   help="the range of hand box heights trained on, MIN,MAX px (drawn log-uniform)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (one line per epoch instead)")
    return p


class AppearanceOptions(BaseModel):
    """`python -m offline.train_appearance`: the data, the outputs and the settings the command line may change;
    the defaults are the command line's (appearance_options builds these from its flags)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    data: str | None = None  # the shared data folder; None: $SKYHAND_DATA, else ../shared/data
    out: Path | None = None  # where the model files go; None: models/
    train_list: Path | None = None  # the ids the model may train on; None: models/gesture_train_photos.txt
    epochs: int = Field(default=AppearanceConfig.epochs, ge=1)
    seed: int = AppearanceConfig.seed
    input_size: int = AppearanceConfig.input_size
    context: float = AppearanceConfig.context
    channels: tuple[int, ...] = AppearanceConfig.channels  # one per stage of AppearanceConfig.convs_per_stage
    shift: float = Field(default=AppearanceConfig.shift, ge=0.0, lt=1.0)
    box_scale: float = Field(default=AppearanceConfig.box_scale, ge=0.0, lt=1.0)
    hand_px_min: float = AppearanceConfig.hand_px_min
    hand_px_max: float = AppearanceConfig.hand_px_max
    quiet: bool = False

    def config(self) -> AppearanceConfig:
        return AppearanceConfig(seed=self.seed, epochs=self.epochs, input_size=self.input_size, context=self.context,
                                channels=self.channels, shift=self.shift, box_scale=self.box_scale,
                                hand_px_min=self.hand_px_min, hand_px_max=self.hand_px_max)


class OptionError(ValueError):
    """A command-line value the trainer cannot use; the message names the flag."""


def appearance_options(args: argparse.Namespace) -> AppearanceOptions:
    """The options of the parsed command line."""
    if args.epochs < 1:
        raise OptionError("--epochs must be at least 1")
    channels = tuple(int(c) for c in args.channels.split(","))
    convs = AppearanceConfig.convs_per_stage
    if len(channels) != len(convs):
        raise OptionError(f"--channels needs {len(convs)} stages, got {channels}")
    if not 0.0 <= args.shift < 1.0 or not 0.0 <= args.box_scale < 1.0:
        raise OptionError("--shift and --box-scale must be in [0, 1)")
    try:
        hand_px_min, hand_px_max = (float(v) for v in args.hand_px.split(","))
    except ValueError:
        raise OptionError(f"--hand-px must be MIN,MAX in pixels, got {args.hand_px!r}") from None
    if not 1.0 <= hand_px_min < hand_px_max:
        raise OptionError(f"--hand-px needs 1 <= MIN < MAX, got {args.hand_px!r}")
    return AppearanceOptions(data=args.data, out=args.out, train_list=args.train_list, epochs=args.epochs,
                             seed=args.seed, input_size=args.input_size, context=args.context, channels=channels,
                             shift=args.shift, box_scale=args.box_scale, hand_px_min=hand_px_min,
                             hand_px_max=hand_px_max, quiet=args.quiet)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        import torch  # noqa: F401
    except ImportError as exc:
        _log(f"error: training needs torch and onnx: .venv/bin/pip install torch==2.13.0 onnx==1.23.2 ({exc})")
        return 2
    try:
        options = appearance_options(args)
    except OptionError as exc:
        _log(f"error: {exc}")
        return 2
    return run(options)


def run(options: AppearanceOptions) -> int:
    """Train on the listed photos, export the ONNX model, check it against torch and write its card."""
    import onnxruntime as ort
    import torch

    from shared.config import models_dir

    cfg = options.config()
    photos_dir = resolve_data_dir(options.data) / PHOTOS_REL
    out_dir = options.out if options.out is not None else Path(models_dir())
    train_list = options.train_list if options.train_list is not None else Path(models_dir()) / TRAIN_PHOTOS_FILE
    t0 = time.time()
    try:
        if not photos_dir.is_dir():
            raise ds.DataError(f"photo folder not found: {photos_dir} (set --data or SKYHAND_DATA to the shared data)")
        photos = load_photos(photos_dir, read_train_ids(train_list), "train", cfg.labels, progress=not options.quiet)
    except ds.DataError as exc:
        _log(f"error: {exc}")
        return 2
    _log(f"{len(photos.images)} train photos from {photos_dir}")
    model, temperature, report = train(photos, cfg, progress=not options.quiet)
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / MODEL_FILE
    export_onnx(model, temperature, cfg, onnx_path)
    (out_dir / LABELS_FILE).write_text(json.dumps(list(cfg.labels), indent=2) + "\n", encoding="utf-8")

    # The exported graph must give the torch model's calibrated probabilities.
    probe = torch.rand(4, 3, cfg.input_size, cfg.input_size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        want = torch.softmax(logits(model, probe, cfg) / temperature, dim=1).numpy()
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run([OUTPUT_NAME], {INPUT_NAME: probe.numpy()})[0]
    if not np.allclose(got, want, atol=1e-4):
        _log(f"error: exported ONNX disagrees with torch (max diff {np.abs(got - want).max():.2e})")
        return 1
    sha = file_sha256(onnx_path)
    n_params = sum(p.numel() for p in model.parameters())
    card = model_card(cfg, report, temperature, onnx_path, sha, n_params, seconds=round(time.time() - t0))
    (out_dir / CARD_FILE).write_text(json.dumps(card, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    cal = report["calibrated"]
    _log(f"wrote {onnx_path} ({onnx_path.stat().st_size} bytes, {n_params} parameters, T={temperature:.3f})")
    print(f"val_accuracy={cal['floor0.0']['accuracy']} val_false_action_rate={cal['floor0.0']['false_action_rate']} "
          f"val_ece={cal['ece']} temperature={temperature:.4f} model_hash={sha[:12]} "
          f"onnx_bytes={onnx_path.stat().st_size} seconds={round(time.time() - t0)}")
    return 0


def model_card(cfg: AppearanceConfig, report: dict, temperature: float, onnx_path: Path, sha: str, n_params: int,
               seconds: int) -> dict:
    return {
        "model": MODEL_FILE,
        "sha256": sha,
        "model_hash": sha[:12],
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "labels": list(cfg.labels),
        "input": {"name": INPUT_NAME, "shape": ["N", 3, cfg.input_size, cfg.input_size],
                  "format": "RGB float32 in [0, 1], a square window of context x the hand box's longer side",
                  "context": cfg.context, "run_time_fill": "replicate (the box's edge pixels fill the window)"},
        "output": {"name": OUTPUT_NAME, "calibration": f"softmax(logits / {temperature:.4f}), temperature fitted "
                   "on the validation crops"},
        "architecture": {"channels": list(cfg.channels), "convs_per_stage": list(cfg.convs_per_stage),
                         "parameters": int(n_params), "onnx_bytes": onnx_path.stat().st_size},
        "data": {
            "source": "HaGRID hand crops, $SKYHAND_DATA/photos (CC BY-SA 4.0)",
            "train_ids": f"models/{TRAIN_PHOTOS_FILE} (the landmark model's train part); the other photos are held "
                         "out, photos_wide/ and scenes/ never train",
            "train_photos": report["n_train_photos"],
            "val_photos": report["n_val_photos"],
            "train_counts": report["train_counts"],
            "class_mapping": "palm, stop -> open_palm; fist; like -> thumbs_up; dislike -> thumbs_down; one -> "
                             "pointing_up; peace -> victory; everything else (call, mute, ok, rock, stop_inverted, "
                             "none) -> other",
            "range_simulation": f"context band = edge replicate; box shift ±{cfg.shift:.0%}, "
                                f"scale ±{cfg.box_scale:.0%}; rotation ±15°; flip; brightness/contrast ±25 %; "
                                "hand box height log-uniform "
                                f"{cfg.hand_px_min:g}-{cfg.hand_px_max:g} px (INTER_AREA); JPEG q{JPEG_QUALITY}",
        },
        "training": {**{k: v for k, v in asdict(cfg).items() if k != "labels"}, "seconds": seconds},
        "validation": {k: report[k] for k in ("best_epoch", "temperature", "uncalibrated", "calibrated", "val_crops",
                                              "history")},
        "evaluation": "bench/appearance_range.py (held-out photos by hand height; scenes/ range protocol, oracle box)",
    }


if __name__ == "__main__":
    sys.exit(main())
