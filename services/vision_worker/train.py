"""Train the gesture classifier (`skyhand train`): a small MLP on the shared kz42 landmark rows.

Validation is person-disjoint: leave-one-group-out over the recorder groups (each group is one person or team),
so every validation row is scored by a model that never saw its recorder. The reported figures pool those
held-out predictions; the shipped model is then trained once on every group.

Outputs (in --out, default models/): gesture_classifier.onnx (input "features" [N, 42], output softmax "probs"),
gesture_labels.json (labels in output order) and gesture_model_card.json.

torch is imported here only: services run the exported ONNX with onnxruntime.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from services.vision_worker.classifier import LABELS_FILE, MODEL_FILE
from services.vision_worker.features import N_FEATURES, normalize_kz42

if TYPE_CHECKING:  # for annotations only: torch is imported at run time inside the trainer
    import torch

CARD_FILE = "gesture_model_card.json"
CSV_REL = Path("landmarks") / "landmarks_kz42.csv"

# Output order of the model. `other` is a real hand shape that is no command: the drone must not act on it.
CLASSES: tuple[str, ...] = (
    "open_palm",
    "fist",
    "thumbs_up",
    "thumbs_down",
    "pointing_up",
    "victory",
    "point_left_user",
    "point_right_user",
    "other",
)
# `unknown`: the source label does not say which shape it is. `pointing_any`: a pointer whose direction varies
# from row to row, so it cannot be given one of the three directional classes.
SKIPPED_TARGETS = ("unknown", "pointing_any")
# Mirroring a hand turns the user's left into the user's right; every other class keeps its meaning.
MIRROR_SWAP = {"point_left_user": "point_right_user", "point_right_user": "point_left_user"}
# Rotating a pointing hand by a quarter turn about the wrist gives another pointing direction. With y down, a
# +90° rotation maps (x, y) -> (-y, x): up -> the image's right (= the user's right in the mirrored training
# frames). Pointing down is not a class, so rotations that would give it are not made.
QUARTER_TURNS: tuple[tuple[str, int, str], ...] = (
    ("pointing_up", +90, "point_right_user"),
    ("pointing_up", -90, "point_left_user"),
    ("point_left_user", +90, "pointing_up"),
    ("point_right_user", -90, "pointing_up"),
)


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 1234
    epochs: int = 30
    batch_size: int = 256
    lr: float = 3e-3
    weight_decay: float = 1e-4
    hidden: tuple[int, ...] = (128, 64)
    dropout: float = 0.1
    rot_deg: float = 15.0
    scale_jitter: float = 0.12
    noise_std: float = 0.015
    mirror_p: float = 0.5
    # Inverse-frequency class weights raised to this power: 1 fully balances the classes, 0 ignores frequency.
    # Partial balancing keeps the rare pointing classes from being drowned by `other` without making the model
    # eager to fire a command on an ambiguous hand.
    class_weight_power: float = 0.5


@dataclass
class Dataset:
    x: np.ndarray  # (n, 42) float32
    y: np.ndarray  # (n,) int64 index into CLASSES
    groups: np.ndarray  # (n,) str
    raw: np.ndarray  # (n,) str: the source's own label, for the error breakdown
    counts_by_target: dict[str, int] = field(default_factory=dict)


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def resolve_data_dir(arg: str | None) -> Path:
    """--data, else SKYHAND_DATA, else ../shared/data: a relative path is taken from the current directory first,
    then from the repository root (so `skyhand train` works from either)."""
    raw = arg or os.environ.get("SKYHAND_DATA") or "../shared/data"
    path = Path(raw)
    if path.is_absolute():
        return path
    if path.exists():
        return path
    repo_root = Path(__file__).resolve().parents[2]
    return repo_root / path


def load_csv(path: Path) -> Dataset:
    """Rows of the training classes; targets in SKIPPED_TARGETS are dropped, anything else unexpected is an error."""
    index = {c: i for i, c in enumerate(CLASSES)}
    xs: list[list[float]] = []
    ys: list[int] = []
    gs: list[str] = []
    raws: list[str] = []
    counts: dict[str, int] = {}
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        cols = [f"{a}{i}" for i in range(21) for a in ("x", "y")]
        missing = [c for c in ("group", "target", "mirrored_frame", *cols) if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path} lacks columns {missing[:5]}…: is it the kz42 layout?")
        for row in reader:
            target = row["target"]
            counts[target] = counts.get(target, 0) + 1
            if target in SKIPPED_TARGETS:
                continue
            if target not in index:
                raise ValueError(f"{path}: unexpected target {target!r}")
            if row["mirrored_frame"] != "1":
                # Every row is mirrored today; an unmirrored one would need x negated to match the others.
                raise ValueError(f"{path}: a row with mirrored_frame={row['mirrored_frame']} (not handled)")
            xs.append([float(row[c]) for c in cols])
            ys.append(index[target])
            gs.append(row["group"])
            raws.append(row.get("label_raw", ""))
    return Dataset(
        x=np.asarray(xs, dtype=np.float32),
        y=np.asarray(ys, dtype=np.int64),
        groups=np.asarray(gs),
        raw=np.asarray(raws),
        counts_by_target=dict(sorted(counts.items())),
    )


def _rotate(x: np.ndarray, degrees: float) -> np.ndarray:
    pts = x.reshape(-1, 21, 2).astype(np.float64)
    t = math.radians(degrees)
    c, s = math.cos(t), math.sin(t)
    out = np.empty_like(pts)
    out[..., 0] = c * pts[..., 0] - s * pts[..., 1]
    out[..., 1] = s * pts[..., 0] + c * pts[..., 1]
    # A rotation changes which coordinate is largest, so the max-abs divisor is applied again.
    return normalize_kz42(out.reshape(-1, N_FEATURES))


def _thumb_off_vertical(x: np.ndarray) -> np.ndarray:
    """|cos| of the angle between the thumb (landmark 2 -> 4) and the vertical axis: 1 = straight up or down."""
    pts = x.reshape(-1, 21, 2)
    d = pts[:, 4] - pts[:, 2]
    norm = np.linalg.norm(d, axis=1)
    norm[norm == 0] = 1.0
    return np.abs(d[:, 1]) / norm


def synthesize(x: np.ndarray, y: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training rows plus copies made by large rotations, whose meaning is known from the geometry.

    - Quarter turns between pointing directions (QUARTER_TURNS): pointing_up comes from one recorder only and
      point_left_user from another, so without them a person-disjoint fold would often lack a class entirely.
    - Pointing down (any pointing class turned to point at the floor) -> other: it is no command.
    - A thumb held sideways (thumbs_up/down turned 65-115°, kept only where the thumb ends up at least 55° off
      the vertical) -> other: "thumb pointing left/right" is a real non-command shape (one recorder's Left and
      Right), and without it the model would read every tilted thumb as a thumbs_up/down command.
    """
    index = {c: i for i, c in enumerate(CLASSES)}
    rng = np.random.default_rng(seed)
    out_x: list[np.ndarray] = [x]
    out_y: list[np.ndarray] = [y]

    def add(rows: np.ndarray, label: str) -> None:
        if len(rows):
            out_x.append(rows)
            out_y.append(np.full(len(rows), index[label], dtype=np.int64))

    for src, deg, dst in QUARTER_TURNS:
        add(_rotate(x[y == index[src]], deg), dst)
    add(_rotate(x[y == index["pointing_up"]], 180), "other")
    add(_rotate(x[y == index["point_left_user"]], -90), "other")
    add(_rotate(x[y == index["point_right_user"]], +90), "other")
    thumbs = x[(y == index["thumbs_up"]) | (y == index["thumbs_down"])]
    if len(thumbs):
        angles = rng.uniform(65.0, 115.0, len(thumbs)) * rng.choice([-1.0, 1.0], len(thumbs))
        turned = np.concatenate([_rotate(row[None], float(a)) for row, a in zip(thumbs, angles, strict=True)])
        add(turned[_thumb_off_vertical(turned) <= math.cos(math.radians(55.0))], "other")
    return np.concatenate(out_x), np.concatenate(out_y)


def class_weights(y: np.ndarray, power: float) -> np.ndarray:
    counts = np.bincount(y, minlength=len(CLASSES)).astype(np.float64)
    w = np.zeros(len(CLASSES))
    present = counts > 0
    w[present] = (counts[present].sum() / (present.sum() * counts[present])) ** power
    # Normalise so the average weight per training row is 1 and the learning rate keeps its meaning.
    w *= counts.sum() / float((w * counts).sum())
    return w.astype(np.float32)


class _Trainer:
    """Holds the torch pieces; created only inside `main`, so importing this module does not import torch."""

    def __init__(self, cfg: TrainConfig) -> None:
        import torch

        self.torch = torch
        self.cfg = cfg
        torch.set_num_threads(1)
        torch.use_deterministic_algorithms(True)
        index = {c: i for i, c in enumerate(CLASSES)}
        perm = list(range(len(CLASSES)))
        for a, b in MIRROR_SWAP.items():
            perm[index[a]] = index[b]
        self.mirror_perm = torch.tensor(perm, dtype=torch.long)

    def build(self) -> torch.nn.Module:
        nn = self.torch.nn
        layers: list[nn.Module] = []
        width = N_FEATURES
        for h in self.cfg.hidden:
            layers += [nn.Linear(width, h), nn.ReLU(), nn.Dropout(self.cfg.dropout)]
            width = h
        layers.append(nn.Linear(width, len(CLASSES)))
        return nn.Sequential(*layers)

    def augment(self, xb: torch.Tensor, yb: torch.Tensor, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        torch = self.torch
        cfg = self.cfg
        n = xb.shape[0]
        pts = xb.view(n, 21, 2).clone()
        # Mirror: the other hand (or the other camera convention); left/right pointing swap their labels.
        flip = torch.rand(n, generator=gen) < cfg.mirror_p
        pts[flip, :, 0] = -pts[flip, :, 0]
        yb = torch.where(flip, self.mirror_perm[yb], yb)
        # Small in-plane rotation: people hold their hand a little tilted.
        ang = (torch.rand(n, generator=gen) * 2 - 1) * math.radians(cfg.rot_deg)
        c, s = torch.cos(ang)[:, None], torch.sin(ang)[:, None]
        x0, y0 = pts[..., 0], pts[..., 1]
        pts = torch.stack((c * x0 - s * y0, s * x0 + c * y0), dim=-1)
        # Independent x/y scale: a hand turned a little away from the camera looks narrower or shorter.
        sc = 1 + (torch.rand(n, 1, 2, generator=gen) * 2 - 1) * cfg.scale_jitter
        pts = pts * sc
        # Landmark jitter, as MediaPipe's own estimates wobble from frame to frame; the wrist stays the origin.
        pts = pts + torch.randn(pts.shape, generator=gen) * cfg.noise_std
        pts = pts - pts[:, :1, :]
        flat = pts.reshape(n, N_FEATURES)
        peak = flat.abs().amax(dim=1, keepdim=True).clamp_min(1e-6)
        return flat / peak, yb

    def fit(self, x: np.ndarray, y: np.ndarray, seed: int, progress: object | None = None) -> torch.nn.Module:
        torch = self.torch
        cfg = self.cfg
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        model = self.build()
        xt = torch.from_numpy(x)
        yt = torch.from_numpy(y)
        weights = torch.from_numpy(class_weights(y, cfg.class_weight_power))
        loss_fn = torch.nn.CrossEntropyLoss(weight=weights, label_smoothing=0.05)
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        steps_per_epoch = max(1, math.ceil(len(x) / cfg.batch_size))
        sched = torch.optim.lr_scheduler.OneCycleLR(
            opt, max_lr=cfg.lr, total_steps=cfg.epochs * steps_per_epoch, pct_start=0.15
        )
        model.train()
        for _epoch in range(cfg.epochs):
            order = torch.randperm(len(x), generator=gen)
            for i in range(steps_per_epoch):
                idx = order[i * cfg.batch_size : (i + 1) * cfg.batch_size]
                xb, yb = self.augment(xt[idx], yt[idx], gen)
                loss = loss_fn(model(xb), yb)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
            if progress is not None:
                progress.update(1)  # type: ignore[attr-defined]
        model.eval()
        return model

    def predict_proba(self, model: torch.nn.Module, x: np.ndarray) -> np.ndarray:
        torch = self.torch
        with torch.no_grad():
            return torch.softmax(model(torch.from_numpy(x)), dim=1).numpy()


def export_onnx(model: object, path: Path) -> bytes:
    """Write the MLP as a plain ONNX graph (Gemm/Relu/Softmax, opset 17) from its weights.

    Built with onnx.helper rather than torch.onnx: the bytes depend only on the weights (deterministic, no
    exporter version in the graph), and torch's exporters need extra packages (onnxscript) or are deprecated.
    """
    import onnx
    import torch
    from onnx import TensorProto, helper, numpy_helper

    linears = [m for m in model if isinstance(m, torch.nn.Linear)]  # type: ignore[attr-defined]
    nodes = []
    inits = []
    prev = "features"
    for i, lin in enumerate(linears):
        w = lin.weight.detach().numpy().astype(np.float32)
        b = lin.bias.detach().numpy().astype(np.float32)
        inits += [numpy_helper.from_array(w, f"fc{i}.weight"), numpy_helper.from_array(b, f"fc{i}.bias")]
        out = f"fc{i}" if i < len(linears) - 1 else "logits"
        nodes.append(helper.make_node("Gemm", [prev, f"fc{i}.weight", f"fc{i}.bias"], [out], transB=1))
        if i < len(linears) - 1:
            nodes.append(helper.make_node("Relu", [out], [f"relu{i}"]))
            out = f"relu{i}"
        prev = out
    nodes.append(helper.make_node("Softmax", ["logits"], ["probs"], axis=1))
    graph = helper.make_graph(
        nodes,
        "skyhand_gesture_mlp",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["N", N_FEATURES])],
        [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["N", len(CLASSES)])],
        initializer=inits,
    )
    onnx_model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="skyhand-train", ir_version=8
    )
    onnx_model.doc_string = "kz42 hand-landmark gesture classifier; labels in gesture_labels.json"
    onnx.checker.check_model(onnx_model, full_check=True)
    data = onnx_model.SerializeToString(deterministic=True)
    path.write_bytes(data)
    return data


def scores(y_true: np.ndarray, y_pred: np.ndarray) -> dict:
    """Per-class precision/recall/F1 plus overall figures, and the confusion matrix (rows = truth)."""
    k = len(CLASSES)
    cm = np.zeros((k, k), dtype=np.int64)
    np.add.at(cm, (y_true, y_pred), 1)
    per_class: dict[str, dict[str, float | int]] = {}
    f1s: list[float] = []
    recalls: list[float] = []
    for i, name in enumerate(CLASSES):
        tp = int(cm[i, i])
        support = int(cm[i].sum())
        predicted = int(cm[:, i].sum())
        precision = tp / predicted if predicted else 0.0
        recall = tp / support if support else 0.0
        f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
        per_class[name] = {
            "precision": round(precision, 4),
            "recall": round(recall, 4),
            "f1": round(f1, 4),
            "support": support,
        }
        if support:
            f1s.append(f1)
            recalls.append(recall)
    other = CLASSES.index("other")
    other_rows = int(cm[other].sum())
    overall = {
        "accuracy": round(float(np.trace(cm)) / max(1, int(cm.sum())), 4),
        "macro_f1": round(float(np.mean(f1s)), 4),
        "balanced_accuracy": round(float(np.mean(recalls)), 4),
        # The safety figure: how often a hand that is no command would be read as one.
        "other_read_as_command": round(1.0 - cm[other, other] / other_rows, 4) if other_rows else None,
        "rows": int(cm.sum()),
    }
    return {"per_class": per_class, "overall": overall, "confusion": cm.tolist()}


def threshold_table(y_true: np.ndarray, probs: np.ndarray, thresholds: Sequence[float]) -> list[dict]:
    """What a score threshold buys: commands still recognised vs non-command hands that would still act."""
    other = CLASSES.index("other")
    pred = probs.argmax(axis=1)
    score = probs.max(axis=1)
    is_cmd = y_true != other
    rows = []
    for t in thresholds:
        fired = (pred != other) & (score >= t)
        rows.append(
            {
                "min_score": t,
                "command_recall": round(float((fired & (pred == y_true))[is_cmd].mean()), 4),
                "command_wrong_command": round(float((fired & (pred != y_true))[is_cmd].mean()), 4),
                "other_read_as_command": round(float(fired[~is_cmd].mean()), 4),
            }
        )
    return rows


def _shape_key(label_raw: str) -> str:
    return "".join(ch for ch in label_raw.lower() if ch.isalnum())


def other_by_familiarity(ds: Dataset, pred: np.ndarray) -> dict:
    """`other` recall split by whether the same shape (by source label, e.g. OK) is recorded by another group.

    Leave-one-group-out also leaves out shapes that only one recorder made (horns, four, call-me…), so the
    pooled `other` figure mixes "new person" with "shape never seen"; this separates the two.
    """
    other = CLASSES.index("other")
    keys = np.array([_shape_key(r) for r in ds.raw])
    is_other = ds.y == other
    seen = np.zeros(len(ds.y), dtype=bool)
    for i in np.nonzero(is_other)[0]:
        seen[i] = bool(np.any(is_other & (keys == keys[i]) & (ds.groups != ds.groups[i])))
    out = {}
    for name, sel in (
        ("shape_recorded_by_another_group", is_other & seen),
        ("shape_unique_to_its_group", is_other & ~seen),
    ):
        shapes = sorted({f"{g}:{r}" for g, r in zip(ds.groups[sel], ds.raw[sel], strict=True)})
        out[name] = {
            "rows": int(sel.sum()),
            "recall": round(float((pred[sel] == other).mean()), 4) if sel.any() else None,
            "shapes": shapes,
        }
    return out


def format_report(result: dict) -> str:
    lines = [f"{'class':<18}{'precision':>10}{'recall':>8}{'f1':>8}{'support':>9}"]
    for name, s in result["per_class"].items():
        lines.append(f"{name:<18}{s['precision']:>10.3f}{s['recall']:>8.3f}{s['f1']:>8.3f}{s['support']:>9d}")
    o = result["overall"]
    lines.append(
        f"overall: accuracy {o['accuracy']:.3f}  macro-F1 {o['macro_f1']:.3f}  balanced accuracy "
        f"{o['balanced_accuracy']:.3f}  other read as a command {o['other_read_as_command']:.3f}  rows {o['rows']}"
    )
    return "\n".join(lines)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skyhand train", description="Train the kz42 gesture classifier.")
    parser.add_argument("--data", help="shared data folder (default: $SKYHAND_DATA or ../shared/data)")
    parser.add_argument("--out", type=Path, default=None, help="models folder (default: models/ in the project)")
    parser.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    parser.add_argument("--seed", type=int, default=TrainConfig.seed)
    parser.add_argument("--no-cv", action="store_true", help="skip the person-disjoint validation (faster)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)

    try:
        import torch
        from tqdm import tqdm
    except ImportError as exc:
        _log(f"error: training needs torch and onnx: .venv/bin/pip install torch==2.13.0 onnx==1.23.2 ({exc})")
        return 2

    data_dir = resolve_data_dir(args.data)
    csv_path = data_dir / CSV_REL
    if not csv_path.is_file():
        _log(f"error: {csv_path} not found; set SKYHAND_DATA to the shared data folder")
        return 2
    out_dir = args.out if args.out is not None else Path(__file__).resolve().parents[2] / "models"
    out_dir.mkdir(parents=True, exist_ok=True)

    t_start = time.perf_counter()
    cfg = TrainConfig(seed=args.seed, epochs=args.epochs)
    ds = load_csv(csv_path)
    groups = sorted(set(ds.groups.tolist()))
    _log(f"loaded {len(ds.y)} rows of {len(CLASSES)} classes from {len(groups)} recorder groups ({CSV_REL})")
    trainer = _Trainer(cfg)

    folds = [] if args.no_cv else groups
    bar = tqdm(total=cfg.epochs * (len(folds) + 1), desc="training", unit="epoch", disable=args.quiet)
    val_probs = np.zeros((len(ds.y), len(CLASSES)), dtype=np.float32)
    per_group: dict[str, dict[str, float | int]] = {}
    for k, g in enumerate(folds):
        bar.set_postfix_str(f"held-out {g}")
        held = ds.groups == g
        xtr, ytr = synthesize(ds.x[~held], ds.y[~held], seed=cfg.seed + 1 + k)
        model = trainer.fit(xtr, ytr, seed=cfg.seed + 1 + k, progress=bar)
        probs = trainer.predict_proba(model, ds.x[held])
        val_probs[held] = probs
        pred = probs.argmax(axis=1)
        per_group[g] = {"rows": int(held.sum()), "accuracy": round(float((pred == ds.y[held]).mean()), 4)}

    bar.set_postfix_str("final model, all groups")
    xall, yall = synthesize(ds.x, ds.y, seed=cfg.seed)
    final = trainer.fit(xall, yall, seed=cfg.seed, progress=bar)
    bar.close()

    onnx_path = out_dir / MODEL_FILE
    export_onnx(final, onnx_path)
    # The exported graph must agree with torch, or the figures below would describe another model.
    import onnxruntime as ort

    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run(["probs"], {"features": ds.x[:512]})[0]
    want = trainer.predict_proba(final, ds.x[:512])
    if not np.allclose(got, want, atol=1e-5):
        _log(f"error: ONNX output differs from torch by {np.abs(got - want).max():.2e}")
        return 1
    (out_dir / LABELS_FILE).write_text(json.dumps(list(CLASSES), indent=2) + "\n", encoding="utf-8")
    train_acc = float((want.argmax(1) == ds.y[:512]).mean())

    validation: dict | None = None
    if folds:
        val_pred = val_probs.argmax(axis=1)
        validation = scores(ds.y, val_pred)
        validation["thresholds"] = threshold_table(ds.y, val_probs, (0.0, 0.5, 0.7, 0.8, 0.9))
        validation["other_by_shape_familiarity"] = other_by_familiarity(ds, val_pred)
        validation["protocol"] = (
            "leave-one-group-out over recorder groups (person-disjoint): each row scored by a model trained "
            "without its group; figures pool all held-out rows. Training rows of each fold were augmented "
            "(quarter-turn pointing copies, pointing-down and sideways-thumb copies as other, mirror with left/right "
            "swap, rotation, scale, noise); held-out rows were not."
        )
        validation["per_group"] = per_group
        _log("person-disjoint validation (leave-one-group-out):\n" + format_report(validation))
        fam = validation["other_by_shape_familiarity"]
        _log(
            "other recall, shape also recorded by another group: "
            f"{fam['shape_recorded_by_another_group']['recall']} (n={fam['shape_recorded_by_another_group']['rows']}); "
            f"shape unique to the held-out group: {fam['shape_unique_to_its_group']['recall']} "
            f"(n={fam['shape_unique_to_its_group']['rows']})"
        )
        for t in validation["thresholds"]:
            _log(
                f"min score {t['min_score']:.1f}: command recall {t['command_recall']:.3f}, wrong command "
                f"{t['command_wrong_command']:.3f}, other read as command {t['other_read_as_command']:.3f}"
            )
        _log(
            "per group accuracy: " + ", ".join(f"{g} {v['accuracy']:.3f} (n={v['rows']})" for g, v in per_group.items())
        )

    onnx_sha = file_sha256(onnx_path)
    per_class_rows = {c: int((ds.y == i).sum()) for i, c in enumerate(CLASSES)}
    per_class_groups = {c: sorted(set(ds.groups[ds.y == i].tolist())) for i, c in enumerate(CLASSES)}
    card = {
        "model": MODEL_FILE,
        "sha256": onnx_sha,
        "model_hash": onnx_sha[:12],
        "date": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        "labels": list(CLASSES),
        "input": {"name": "features", "shape": ["N", N_FEATURES], "layout": "kz42 (see features.py)"},
        "output": {"name": "probs", "shape": ["N", len(CLASSES)], "kind": "softmax"},
        "feature_convention": "mirrored (selfie) frame: negative x = the user's own left; "
        "unmirrored cameras negate x (kz42_features(mirrored=False))",
        "data": {
            "file": f"$SKYHAND_DATA/{CSV_REL.as_posix()}",
            "sha256": file_sha256(csv_path),
            "rows_by_target_in_file": ds.counts_by_target,
            "skipped_targets": list(SKIPPED_TARGETS),
            "rows_used_by_class": per_class_rows,
            "groups_by_class": per_class_groups,
            "groups": groups,
            "licence": "rows from public repositories of the Kazuhito00 keypoint logger (Apache-2.0), see SOURCES.md",
        },
        "training": {
            "framework": f"torch {torch.__version__}",
            "architecture": f"MLP {N_FEATURES}-" + "-".join(str(h) for h in cfg.hidden) + f"-{len(CLASSES)}, ReLU",
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()},
            "synthetic_copies": [f"{s} {d:+d}° -> {t}" for s, d, t in QUARTER_TURNS]
            + [
                "pointing_up 180°, point_left_user -90°, point_right_user +90° (pointing down) -> other",
                "thumbs_up/down turned ±65-115° with the thumb >= 55° off vertical (thumb sideways) -> other",
            ],
            "mirror_swaps": MIRROR_SWAP,
            "loss": "cross-entropy, class weights (inverse frequency)^power, label smoothing 0.05",
            "seconds": round(time.perf_counter() - t_start, 1),
            "train_accuracy_first_512_rows": round(train_acc, 4),
        },
        "validation": validation,
        "limits": [
            "pointing_up rows come from one recorder (g06) and point_left_user from one (g11); their held-out "
            "scores rest on quarter-turn copies of the other pointing directions",
            "other is open-ended: a non-command shape no training recorder made (held out: horns, yo, four, "
            "call-me, pinch, gun) is mostly read as the nearest command; see other_by_shape_familiarity",
            "landmark rows only: says nothing about whether MediaPipe finds the hand (distance, light)",
        ],
    }
    (out_dir / CARD_FILE).write_text(json.dumps(card, indent=2, ensure_ascii=False) + "\n", encoding="utf-8")
    _log(f"wrote {onnx_path.name} (sha256 {onnx_sha}), {LABELS_FILE}, {CARD_FILE} to {out_dir}")
    _log(f"done in {time.perf_counter() - t_start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
