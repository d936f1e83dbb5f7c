"""bench/receding.py's slot replay: a hand's frames, slot by slot, through the commander's voting."""

from __future__ import annotations

import json
from pathlib import Path

from bench import receding


def frames(distance_from: float, readings: list[tuple[str, float]]) -> list[tuple[float, str, float]]:
    return [(round(distance_from + 0.1 * i, 2), g, s) for i, (g, s) in enumerate(readings)]


def test_a_slot_starts_at_every_frame_and_each_is_decided() -> None:
    readings = [("victory", 0.9)] * 9 + [("none", 0.0)] * 11  # 20 frames, 8.0-9.9 m
    decided = receding.slot_decisions(frames(8.0, readings), 15)
    assert [d for d, _ in decided] == [8.7, 8.8, 8.9, 9.0, 9.1, 9.2]  # slots start at 0..5; their middle frame
    # 9, 8, 7, 6, 5 and 4 of 15 frames show victory: a slot needs 60 %, so only the first one decides it.
    assert [g for _, g in decided] == ["victory", None, None, None, None, None]
    assert receding.slot_decisions(frames(8.0, readings[:14]), 15) == []  # no whole slot


def test_slot_table_scores_commands_and_false_actions_by_band(tmp_path: Path) -> None:
    readings = [
        {"class": "peace", "label": "victory", "frames": frames(5.0, [("victory", 0.9)] * 9 + [("none", 0.0)] * 7)},
        {"class": "two_up", "label": "other", "frames": frames(5.0, [("pointing_up", 0.95)] * 16)},
        {"class": "ok", "label": "other", "frames": frames(5.0, [("pointing_up", 0.5)] * 16)},  # unsure: no action
    ]  # 16 frames each, 5.0-6.5 m: slots start at 5.0 and 5.1 m, middles at 5.7 and 5.8 m
    table = receding.slot_table(readings, 15)
    assert set(table) == {5} and table[5]["slots"] == 6
    assert table[5]["commands_decided_right"] == 0.5  # 9 of 15 frames, then 8 of 15: under 60 %
    assert table[5]["false_actions"] == 2 and table[5]["false_action_slots"] == round(2 / 6, 4)
    saved = tmp_path / "rec.json"
    saved.write_text(json.dumps({"hands": 3, "results": [{"pipeline": "tracking", "readings": readings}]}))
    assert receding.main(["--replay", str(saved)]) == 0
