"""The four methods of the paper's comparative study, trained here, and the project's production classifier.

1. `mlp` — landmark features (kz42) → KeypointMLP (Kazuhito00's keypoint classifier; the baseline to beat).
2. `skeleton_cnn` — the paper's own method: the landmarks drawn as a skeleton on a blank 224×224 image → PaperCNN.
3. `crop_cnn` — the raw hand crop (square around the landmark box, 25 % padding, 96×96) → PaperCNN.
4. `skin_cnn` — the same crop with non-skin pixels (YCrCb thresholds) blacked out → PaperCNN.
5. `skyhand` — models/gesture_classifier.onnx through GestureClassifier (not trained here).

Training (`TorchMethod.fit`): Adam lr 0.001, cross-entropy, early stopping on the validation loss (best weights
kept). CNNs: batch 32 (the paper's), horizontal flips; the two crop CNNs also see low-resolution copies of their
crops half the time (a far hand's crop is a blurred upscale; without it they would never see one in training).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from offline.methods.base import HandMethod, HandSample
from offline.methods.render import CROP_SIZE, SKELETON_SIZE, draw_skeleton, low_resolution, skin_segment
from services.vision_worker.features import hand_features, kz42_features

if TYPE_CHECKING:  # annotations only: torch is imported inside the methods that train
    import torch

LOW_RES_SIDES = (10, 14, 20, 28, 40, 56)


@dataclass
class FitConfig:
    max_epochs: int = 8
    patience: int = 2
    batch: int = 32
    lr: float = 1e-3
    seed: int = 0
    flip: bool = True
    low_res: float = 0.0  # probability of a low-resolution crop per training sample
    log_every: int = 1  # epochs between progress lines


@dataclass
class FitReport:
    epochs: int = 0
    best_epoch: int = 0
    best_val_loss: float = float("nan")
    best_val_acc: float = float("nan")
    seconds: float = 0.0
    history: list[dict] = field(default_factory=list)


class TorchMethod(HandMethod):
    """A method whose classifier is a torch module trained on HandSamples."""

    fit_defaults = FitConfig()

    def __init__(self, model: torch.nn.Module | None = None) -> None:
        self.model = model if model is not None else self.build()
        self.model.eval()
        self.fit_report: FitReport | None = None

    def build(self) -> torch.nn.Module:
        raise NotImplementedError

    def to_tensor(self, inputs: np.ndarray) -> torch.Tensor:
        import torch

        return torch.from_numpy(np.ascontiguousarray(inputs, dtype=np.float32))

    def augment(self, sample: HandSample, cfg: FitConfig, rng: np.random.Generator) -> HandSample:
        return sample

    def probabilities(self, inputs: np.ndarray) -> np.ndarray:
        import torch

        self.model.eval()
        with torch.no_grad():
            return torch.softmax(self.model(self.to_tensor(inputs)), dim=1).numpy()

    def fit(self, train: Sequence[HandSample], y_train: np.ndarray, val: Sequence[HandSample], y_val: np.ndarray,
            cfg: FitConfig | None = None, progress: Callable[[str], object] | None = None,
            tqdm_desc: str | None = None) -> FitReport:
        """Train from scratch; y_* are indices into self.labels. Returns the per-epoch history."""
        import torch
        from tqdm import tqdm

        cfg = cfg or self.fit_defaults
        torch.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        self.model = self.build()
        opt = torch.optim.Adam(self.model.parameters(), lr=cfg.lr)
        loss_fn = torch.nn.CrossEntropyLoss()
        yv = torch.from_numpy(np.asarray(y_val, dtype=np.int64))
        rep = FitReport()
        best_state = None
        t0 = time.perf_counter()
        bad = 0
        n = len(train)
        for epoch in range(1, cfg.max_epochs + 1):
            self.model.train()
            order = rng.permutation(n)
            total = 0.0
            bar = tqdm(range(0, n, cfg.batch), desc=f"{tqdm_desc or self.key} epoch {epoch}", unit="batch",
                       leave=False, disable=tqdm_desc is None or n < 50 * cfg.batch)
            for i in bar:
                idx = order[i : i + cfg.batch]
                xb = self.to_tensor(np.stack([self.features(self.augment(train[j], cfg, rng)) for j in idx]))
                yb = torch.from_numpy(np.asarray(y_train, dtype=np.int64)[idx])
                opt.zero_grad()
                loss = loss_fn(self.model(xb), yb)
                loss.backward()
                opt.step()
                total += loss.item() * len(idx)
            self.model.eval()
            logits = []
            with torch.no_grad():
                for i in range(0, len(val), 128):
                    logits.append(self.model(self.to_tensor(np.stack([self.features(s) for s in val[i : i + 128]]))))
            lv = torch.cat(logits)
            val_loss = float(loss_fn(lv, yv))
            val_acc = float((lv.argmax(1) == yv).float().mean())
            rep.history.append({"epoch": epoch, "train_loss": round(total / max(n, 1), 4),
                                "val_loss": round(val_loss, 4), "val_acc": round(val_acc, 4)})
            if progress and (epoch % cfg.log_every == 0 or epoch == 1):
                progress(f"{self.key} epoch {epoch}: train_loss {total / max(n, 1):.4f} val_loss {val_loss:.4f} "
                         f"val_acc {val_acc:.4f}")
            if best_state is None or val_loss < rep.best_val_loss:
                rep.best_val_loss, rep.best_val_acc, rep.best_epoch = val_loss, val_acc, epoch
                best_state = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
                bad = 0
            else:
                bad += 1
                if bad >= cfg.patience:
                    break
        rep.epochs = len(rep.history)
        rep.seconds = round(time.perf_counter() - t0, 2)
        if best_state is not None:
            self.model.load_state_dict(best_state)
        self.model.eval()
        self.fit_report = rep
        return rep

    # -- files ---------------------------------------------------------------------------------------------------

    def save(self, path: Path, meta: dict | None = None) -> None:
        import torch

        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"key": self.key, "labels": list(self.labels), "state_dict": self.model.state_dict(),
                    "fit": asdict(self.fit_report) if self.fit_report else None, "meta": meta or {}}, path)

    @classmethod
    def load(cls, path: Path) -> tuple[TorchMethod, dict]:
        import torch

        blob = torch.load(path, map_location="cpu", weights_only=True)
        if blob.get("key") != cls.key or tuple(blob.get("labels", ())) != cls.labels:
            raise ValueError(f"{path} holds a {blob.get('key')!r} model, not {cls.key!r}")
        m = cls()
        m.model.load_state_dict(blob["state_dict"])
        m.model.eval()
        if blob.get("fit"):
            m.fit_report = FitReport(**blob["fit"])
        return m, blob.get("meta") or {}

    def n_params(self) -> int:
        return sum(p.numel() for p in self.model.parameters())


class MLPMethod(TorchMethod):
    key = "mlp"
    title = "Landmarks → MLP (keypoint classifier)"
    # Kazuhito00's training: up to 1000 epochs of batch 128, early stopping with patience 20.
    fit_defaults = FitConfig(max_epochs=1000, patience=20, batch=128, flip=False, log_every=50)

    def build(self) -> torch.nn.Module:
        from offline.methods.nets import KeypointMLP

        return KeypointMLP(len(self.labels))

    def features(self, sample: HandSample) -> np.ndarray:
        # The drone camera (and HaGRID) is not mirrored: kz42 in the convention of the landmark CSV.
        return kz42_features(sample.points_px, mirrored=False)


class _ImageMethod(TorchMethod):
    size = CROP_SIZE
    channels: tuple[int, int, int, int] = (8, 16, 32, 32)

    def build(self) -> torch.nn.Module:
        from offline.methods.nets import PaperCNN

        return PaperCNN(len(self.labels), self.size, self.channels)

    def to_tensor(self, inputs: np.ndarray) -> torch.Tensor:
        from offline.methods.nets import images_to_tensor

        return images_to_tensor(np.ascontiguousarray(inputs, dtype=np.uint8))

    def augment(self, sample: HandSample, cfg: FitConfig, rng: np.random.Generator) -> HandSample:
        crop, pts = sample.crop, sample.points_px
        if cfg.low_res and rng.random() < cfg.low_res:
            crop = low_resolution(crop, int(rng.choice(LOW_RES_SIDES)))
        if cfg.flip and rng.random() < 0.5:
            crop = crop[:, ::-1]
            pts = pts.copy()
            pts[:, 0] = -pts[:, 0]
        return HandSample(pts, crop)


class SkeletonCNNMethod(_ImageMethod):
    key = "skeleton_cnn"
    title = "Landmark skeleton image → CNN (the paper's method)"
    size = SKELETON_SIZE
    channels = (4, 8, 16, 32)
    fit_defaults = FitConfig(max_epochs=12, patience=3, batch=32)

    def features(self, sample: HandSample) -> np.ndarray:
        return draw_skeleton(sample.points_px, self.size)


class CropCNNMethod(_ImageMethod):
    key = "crop_cnn"
    title = "Hand crop → CNN"
    channels = (8, 16, 32, 64)
    fit_defaults = FitConfig(max_epochs=20, patience=3, batch=32, low_res=0.5)

    def features(self, sample: HandSample) -> np.ndarray:
        return np.ascontiguousarray(sample.crop)


class SkinCNNMethod(_ImageMethod):
    key = "skin_cnn"
    title = "Skin-segmented crop → CNN"
    channels = (8, 16, 32, 64)
    fit_defaults = FitConfig(max_epochs=20, patience=3, batch=32, low_res=0.5)

    def features(self, sample: HandSample) -> np.ndarray:
        return skin_segment(np.ascontiguousarray(sample.crop))


class SkyhandMethod(HandMethod):
    """The production classifier (ONNX via GestureClassifier) on the same landmarks, fed as the pipeline feeds it:
    `features.hand_features` (kz42 + MediaPipe depth) where that exists, else kz42; GestureClassifier takes the
    width its model needs."""

    key = "skyhand"
    title = "Skyhand (current model)"

    def __init__(self, model_path: Path | None = None) -> None:
        from services.vision_worker.classifier import GestureClassifier

        self.classifier = GestureClassifier(model_path)
        self.labels = tuple(self.classifier.labels)

    def features(self, sample: HandSample) -> np.ndarray:
        return hand_features(sample.points_px, mirrored=False)

    def probabilities(self, inputs: np.ndarray) -> np.ndarray:
        return self.classifier.probabilities(inputs)


TRAINED: tuple[type[TorchMethod], ...] = (MLPMethod, SkeletonCNNMethod, CropCNNMethod, SkinCNNMethod)
TRAINED_BY_KEY: dict[str, type[TorchMethod]] = {c.key: c for c in TRAINED}
METHOD_KEYS: tuple[str, ...] = (*TRAINED_BY_KEY, SkyhandMethod.key)


def config_hash(*parts: object) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]
