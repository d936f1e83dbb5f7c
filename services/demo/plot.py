"""Trajectory plot of a demo flight: top view and altitude over time, planned path for reference."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from shared.messages import Telemetry


def plot_trajectory(path: Path, telemetry: Sequence[Telemetry], planned: Sequence[tuple[float, float, float]],
                    title: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, (top, side) = plt.subplots(1, 2, figsize=(12, 5))
    xs = [t.position_m[0] for t in telemetry]
    ys = [t.position_m[1] for t in telemetry]
    zs = [t.position_m[2] for t in telemetry]
    t0 = telemetry[0].stamp_ns if telemetry else 0
    ts = [(t.stamp_ns - t0) / 1e9 for t in telemetry]
    if planned:
        top.plot([p[1] for p in planned], [p[0] for p in planned], "o--", color="grey", label="planned")
    top.plot(ys, xs, color="tab:blue", label="flown (truth)")
    top.plot([0], [0], "k^", markersize=10, label="operator")
    top.set_xlabel("y: operator's left (m)")
    top.set_ylabel("x: away from operator (m)")
    top.invert_xaxis()  # the operator's left drawn on the left, as seen from behind them
    top.set_aspect("equal", adjustable="datalim")
    top.grid(True, alpha=0.3)
    top.legend(loc="best")
    top.set_title("top view")
    side.plot(ts, zs, color="tab:green")
    side.set_xlabel("time (s)")
    side.set_ylabel("altitude (m)")
    side.grid(True, alpha=0.3)
    side.set_title("altitude")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
