"""The commander's vote over decision slots made of the landmark CSV's runs (`skyhand eval open-set --slots`).

A frame-level false-action rate says how often one frame of a shape is read as a command; what flies is a slot's
decision. The CSV's logger wrote a recorder's rows while a key was held, so consecutive rows of one recorder and
label are frames of one held hand (openset.csv_runs). Each run is cut into slots of `frames` consecutive rows,
every row votes with the label its fit read (a command the rejection rule refuses votes `other`, as the
pipeline's reading steps make it), and the commander's DecisionWindow (services/commander/voting.py, at
CommanderSettings' defaults) decides each slot. Every vote puts the operator at 2 m, so the near rule (a slot's
only command decides at 40 %) applies: the permissive case. Photos are single frames of different people and make
no slots.

Scored per rule: the share of an unseen shape's slots that decide a command, and on the recorder folds the share
of command slots decided right and of all slots decided wrong.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.commander.settings import CommanderSettings
from services.commander.voting import DecisionWindow, Vote
from shared.vocabulary import OTHER

SLOT_FRAMES = 15  # half of a 1 s slot at 30 fps: a held shape read over the slot's first half
NEAR_M = 2.0


def slots_of(run: np.ndarray, frames: int) -> list[np.ndarray]:
    """Positions (into `run`) of each slot: consecutive positions of one run, `frames` each (a run's last, shorter
    piece is left out)."""
    out: list[np.ndarray] = []
    if len(run) == 0:
        return out
    starts = np.r_[0, np.nonzero(run[1:] != run[:-1])[0] + 1, len(run)]
    for a, b in itertools.pairwise(starts):
        out += [np.arange(i, i + frames) for i in range(a, b - frames + 1, frames)]
    return out


def window() -> DecisionWindow:
    return CommanderSettings().decision_window()


def decide_slot(labels: Sequence[str], scores: Sequence[float], win: DecisionWindow) -> str | None:
    """The command the slot decides (None: no command; a slot decided `other` gives none either)."""
    for i, (g, sc) in enumerate(zip(labels, scores, strict=True)):
        win.add(Vote(frame_seq=i, gesture=g, score=float(sc), stamp_ns=i, received_ns=i, distance_m=NEAR_M))
    decided = win.close().gesture
    return None if decided is None or decided in win.non_commands else decided


@dataclass(frozen=True)
class FitReadings:
    """What one fit read of the rows it scored, as the commander would see the frames."""

    name: str  # "fold0".., "shape:<name>"
    truth: np.ndarray  # (n,) the label shown
    run: np.ndarray  # (n,) the CSV run of each row (-1: no run, a photo)
    voted: np.ndarray  # (n,) the label each frame votes: `other` where the rejection rule refused the command
    score: np.ndarray  # (n,) the label's probability


def score_slots(readings: Sequence[FitReadings], frames: int = SLOT_FRAMES) -> dict:
    """The unseen shapes' slots that act, mean and worst, and the folds' command slots decided right and slots
    decided wrong."""
    from offline.evaluate import is_correct

    per_shape: dict[str, dict] = {}
    cmd_ok: list[bool] = []
    wrong: list[bool] = []
    for f in readings:
        csv = np.nonzero(f.run >= 0)[0]
        decided = []
        for pos in slots_of(f.run[csv], frames):
            rows = csv[pos]
            decided.append((f.truth[rows[0]], decide_slot(f.voted[rows].tolist(), f.score[rows].tolist(), window())))
        if f.name.startswith("shape:"):
            if decided:
                per_shape[f.name.split(":", 1)[1]] = {
                    "slots": len(decided), "acts": round(float(np.mean([g is not None for _, g in decided])), 4)}
            continue
        for truth, g in decided:
            ok = is_correct(truth, g or OTHER)
            wrong.append(g is not None and not ok)
            if truth != OTHER:
                cmd_ok.append(ok)
    worst = max(per_shape, key=lambda k: per_shape[k]["acts"], default=None)
    return {
        "per_shape": per_shape,
        "unseen_slot_false_action_rate": round(float(np.mean([v["acts"] for v in per_shape.values()])), 4)
        if per_shape else None,
        "worst_shape": worst, "worst_slot_false_action_rate": per_shape[worst]["acts"] if worst else None,
        "command_slot_accuracy": round(float(np.mean(cmd_ok)), 4) if cmd_ok else None,
        "folds_slot_false_action_rate": round(float(np.mean(wrong)), 4) if wrong else None,
        "folds_slots": len(wrong),
    }


def format_slots(reports: Sequence[dict]) -> str:
    """Per CSV shape, the share of its slots that act under each rule; then the folds' slot figures."""
    shapes = list(reports[0]["slots"]["per_shape"])
    ws = [max(14, len(r["rule"]) + 2) for r in reports]

    def cells(values: Sequence[object]) -> str:
        return "".join(f"{_f(v):>{w}}" for v, w in zip(values, ws, strict=True))

    lines = [f"slots of {SLOT_FRAMES} frames (the CSV's runs), the commander's vote: share of slots that act",
             f"{'shape':<16}{'slots':>7}" + "".join(f"{r['rule']:>{w}}" for r, w in zip(reports, ws, strict=True))]
    for s in shapes:
        lines.append(f"{s:<16}{reports[0]['slots']['per_shape'][s]['slots']:>7}"
                     + cells([r["slots"]["per_shape"][s]["acts"] for r in reports]))
    for label, key in (("mean", "unseen_slot_false_action_rate"), ("worst", "worst_slot_false_action_rate"),
                       ("command slots right", "command_slot_accuracy"),
                       ("folds slots wrong", "folds_slot_false_action_rate")):
        lines.append(f"{label:<23}" + cells([r["slots"][key] for r in reports]))
    return "\n".join(lines)


def _f(v: object) -> str:
    return "-" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v)
