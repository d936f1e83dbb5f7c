"""The compared networks (torch; only the bench and the tests import this module).

- `KeypointMLP`: the keypoint classifier of Kazuhito00's hand-gesture-recognition-using-mediapipe, the popular
  landmark approach: 42 → Dropout 0.2 → Dense 20 (ReLU) → Dropout 0.4 → Dense 10 (ReLU) → Dense classes.
- `PaperCNN`: the paper's classifier: four 3×3 conv + ReLU layers, each followed by 2×2 max-pooling, then two dense
  layers with dropout 0.4 between them. Channel counts are small so it trains on two CPU cores in minutes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn


class KeypointMLP(nn.Module):
    def __init__(self, n_classes: int, n_in: int = 42) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Dropout(0.2), nn.Linear(n_in, 20), nn.ReLU(),
            nn.Dropout(0.4), nn.Linear(20, 10), nn.ReLU(),
            nn.Linear(10, n_classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class PaperCNN(nn.Module):
    """Input (n, 3, size, size) float in [-0.5, 0.5]; output logits (n, n_classes). size must be divisible by 16."""

    def __init__(self, n_classes: int, size: int, channels: Sequence[int] = (8, 16, 32, 32), dense: int = 64,
                 dropout: float = 0.4) -> None:
        super().__init__()
        if len(channels) != 4 or size % 16:
            raise ValueError("PaperCNN has four conv/pool stages: four channel counts and a size divisible by 16")
        layers: list[nn.Module] = []
        c = 3
        for o in channels:
            layers += [nn.Conv2d(c, o, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
            c = o
        side = size // 16
        self.features = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(c * side * side, dense), nn.ReLU(), nn.Dropout(dropout),
                                  nn.Linear(dense, n_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def images_to_tensor(images: np.ndarray) -> torch.Tensor:
    """(n, h, w, 3) uint8 → (n, 3, h, w) float32 in [-0.5, 0.5]."""
    t = torch.from_numpy(images).permute(0, 3, 1, 2).float()
    return t / 255.0 - 0.5
