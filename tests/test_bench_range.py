"""bench/range.py's plot from a small saved result (the --replot path): four panels, false actions included."""

from __future__ import annotations

import json
from pathlib import Path

import cv2

from bench import range as range_bench


def per_distance(acc: float, far: float) -> dict:
    return {"accuracy": acc, "commands_read_right": acc - 0.1, "false_action_rate": far, "no_hand": 2, "n": 10}


def test_replot_draws_accuracy_commands_found_and_false_actions(tmp_path: Path) -> None:
    saved = {"frames": 15, "results": {
        "whole-frame ×1": {"per_distance": {"1": per_distance(0.9, 0.0), "5": per_distance(0.6, 0.0)}},
        "long-range-appearance ×N": {"per_distance": {"1": per_distance(0.95, 0.004), "5": per_distance(0.8, 0.03)}},
    }}
    src = tmp_path / "range.json"
    src.write_text(json.dumps(saved))
    assert range_bench.main(["--replot", str(src)]) == 0
    img = cv2.imread(str(tmp_path / "range.png"))
    assert img is not None
    height, width = img.shape[:2]
    assert width > 4 * height  # four panels side by side (three would be 15 × 4.2 in)
