#!/usr/bin/env python3
"""Recognition while the drone flies away from the operator: the shared scenes as a receding video stream.

The range protocol (`skyhand eval range`, bench/range.py) shows every distance as its own still stream, so a
pipeline must find a 14 px hand from nothing. A drone flying out does not: it saw the hand large and can keep it.
This bench builds, for each labelled hand of the scenes, the range protocol's frame (same camera, scaling, JPEG
q70, scoring of the hand nearest the box) at distances from --start to --end metres in steps of --step metres, and
feeds them in that order to one pipeline, as a drone flying out at (step × fps) m/s would see them. The hand is held
the whole time; each frame is scored as the range protocol scores one. The first --lead-in frames, at the start
distance (the drone hovering before it flies out), are not scored.

Columns per distance band: commands read right (command hands whose gesture was read), false-action rate (share of
all frames, command or not, read as a command other than the truth) and frames where a hand was reported at the box.

What flies the drone is not a frame but the commander's decision over a slot of frames (services/commander/voting.py).
A second table replays each hand's frames, in slots of --slot-frames (15: the paper's 1 s at this stream's 15 fps;
one slot from every start frame, so every alignment of the slots counts), through the commander's DecisionWindow
with its default settings. Cells: command slots decided right / slots decided as a wrong command (of all slots), by
the band of the slot's middle frame. --replay JSON re-scores the frames saved by an earlier --json run without
running a pipeline.

Usage: .venv/bin/python bench/receding.py [--pipelines tracking,long-range-appearance] [--start 2 --end 12
--step 0.05] [--lead-in 15] [--every 1] [--num-hands 2] [--slot-frames 15] [--one-core] [--json OUT] [--replay JSON]
The last line is key=value pairs for machines to read.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from offline import dataset as ds
from offline import evaluate as ev
from services.commander.main import CommanderSettings
from services.commander.voting import DecisionWindow, Vote
from services.vision_worker import ranging
from services.vision_worker.pipeline_config import PIPELINES
from shared.config import data_dir
from shared.vocabulary import NO_HAND, NON_COMMANDS, OTHER

BANDS = (1, 2, 3, 4, 5, 6, 8, 10, 12)


def band_of(distance_m: float) -> int:
    """The largest band start at or below the distance (2–3 m is band 2, 8–10 m band 8, and so on)."""
    return max((b for b in BANDS if b <= distance_m + 1e-9), default=BANDS[0])


def flight_distances(start: float, end: float, step: float) -> list[float]:
    count = round((end - start) / step) + 1
    return [round(start + i * step, 4) for i in range(count)]


def run_pipeline(name: str, boxes: list[ds.SceneBox], distances: list[float], log_every: int,
                 lead_in: int = 0, appearance_model: Path | None = None, num_hands: int = 2) -> dict:
    tally: dict[int, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    frame_ms: list[float] = []
    false_by_class: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))  # HaGRID class -> read as
    # Per hand, every scored frame: (distance, gesture, score, farthest estimate), for the slot replay.
    readings: list[dict] = []
    t0 = time.perf_counter()
    # A given appearance model goes only to the pipelines that use one.
    model = appearance_model if PIPELINES[name].appearance else None
    with ev.open_pipeline(None, None, num_hands=num_hands, pipeline=name, appearance_model=model) as pipe:
        for k, sb in enumerate(boxes, 1):
            pipe.reset()
            frames: list[tuple[float, str, float, float | None]] = []  # distance, gesture, score, estimate
            readings.append({"class": sb.hagrid_class, "label": sb.label, "frames": frames})
            for i, smp in enumerate(ev.range_samples([sb], distances)):
                # The drone hovers at the start for a moment before it flies out: those frames are not scored.
                for _ in range(lead_in if i == 0 else 0):
                    pipe.process_jpeg(smp.jpeg)
                result = pipe.process_jpeg(smp.jpeg)
                frame_ms.append(sum(result.timings_ms.values()))
                hand = ev.nearest(result.hands, smp.centre, smp.box_px[3])
                gesture, score = (NO_HAND, 0.0) if hand is None else (hand.gesture, hand.score)
                # What the worker tells the commander's slot vote: the farthest the operator can be.
                estimate = (None if hand is None else
                            ranging.hand_distance_m(hand, ev.FRAME_W, ev.HFOV_DEG, as_open_hand=True))
                frames.append((smp.distance_m, gesture, round(float(score), 4),
                               None if estimate is None else round(estimate, 3)))
                t = tally[band_of(smp.distance_m)]
                truth = sb.label
                t["frames"] += 1
                t["found"] += gesture != NO_HAND
                if ev.is_false_action(truth, gesture):
                    t["false_action"] += 1
                    false_by_class[sb.hagrid_class][gesture] += 1
                if truth not in NON_COMMANDS:
                    t["command_frames"] += 1
                    t["command_right"] += ev.is_correct(truth, gesture)
            if log_every and k % log_every == 0:
                print(f"  {name}: {k}/{len(boxes)} hands, {time.perf_counter() - t0:.0f} s", file=sys.stderr,
                      flush=True)
    per_band = {}
    for b in BANDS:
        counts = tally.get(b)
        if not counts or not counts["frames"]:
            continue
        per_band[b] = {
            "frames": counts["frames"],
            "commands_read_right": (round(counts["command_right"] / counts["command_frames"], 4)
                                    if counts["command_frames"] else None),
            "false_action_rate": round(counts["false_action"] / counts["frames"], 4),
            "found": round(counts["found"] / counts["frames"], 4),
        }
    p50, p99 = (float(np.percentile(frame_ms, q)) for q in (50, 99))
    worst = sorted(false_by_class.items(), key=lambda kv: -sum(kv[1].values()))
    return {"pipeline": name, "per_band": per_band, "frame_p50_ms": round(p50, 2), "frame_p99_ms": round(p99, 2),
            "false_actions_by_class": {c: dict(v) for c, v in worst}, "seconds": round(time.perf_counter() - t0, 1),
            "readings": readings}


def commander_window() -> DecisionWindow:
    """A decision window with the commander's default settings."""
    return CommanderSettings().decision_window()


def slot_decisions(frames: list[Sequence], slot_frames: int) -> list[tuple[float, str | None]]:
    """(distance of the slot's middle frame, the commander's decision) for every whole slot of a hand's frames.

    Every start frame gives a slot (they overlap): where a slot boundary falls is chance, so each is as likely.
    A frame is (distance, gesture, score[, the farthest the operator can be, from the hand's size]): runs saved
    before the estimate was recorded replay without it.
    """
    window = commander_window()
    out = []
    for start in range(len(frames) - slot_frames + 1):
        slot = frames[start:start + slot_frames]
        for seq, frame in enumerate(slot, start):
            estimate = frame[3] if len(frame) > 3 else None
            window.add(Vote(frame_seq=seq, gesture=frame[1], score=frame[2], stamp_ns=seq, received_ns=seq,
                            distance_m=estimate))
        out.append((slot[len(slot) // 2][0], window.close().gesture))
    return out


def slot_table(readings: list[dict], slot_frames: int) -> dict[int, dict]:
    """Per band: command slots decided right, and slots decided as a wrong command."""
    tally: dict[int, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for hand in readings:
        truth = hand["label"]
        for distance, decided in slot_decisions(hand["frames"], slot_frames):
            t = tally[band_of(distance)]
            reading = decided if decided is not None else OTHER  # an unclear slot: the drone holds
            t["slots"] += 1
            t["false_action"] += ev.is_false_action(truth, reading)
            if truth not in NON_COMMANDS:
                t["command_slots"] += 1
                t["command_right"] += ev.is_correct(truth, reading)
    return {b: {"slots": t["slots"],
                "commands_decided_right": round(t["command_right"] / t["command_slots"], 4) if t["command_slots"]
                else None,
                "false_action_slots": round(t["false_action"] / t["slots"], 4),
                "false_actions": t["false_action"]}
            for b, t in sorted(tally.items()) if t["slots"]}


def band_label(b: int) -> str:
    nxt = [x for x in BANDS if x > b]
    return f"{b}–{nxt[0]} m" if nxt else f"≥{b} m"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=Path, default=None, help="scenes folder (default: $SKYHAND_DATA/scenes)")
    ap.add_argument("--pipelines", default="tracking,long-range-appearance")
    ap.add_argument("--start", type=float, default=2.0)
    ap.add_argument("--end", type=float, default=12.0)
    ap.add_argument("--step", type=float, default=0.05, help="metres between frames (0.05 = 0.75 m/s at 15 fps)")
    ap.add_argument("--lead-in", type=int, default=15,
                    help="unscored frames at the start distance first (the drone hovers before it flies out)")
    ap.add_argument("--every", type=int, default=1, help="use every k-th labelled hand (quicker runs)")
    ap.add_argument("--num-hands", type=int, default=2,
                    help="hands the landmarker looks for (default 2, as `skyhand eval range`; the worker uses 1)")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--appearance-model", type=Path, default=None,
                    help="appearance ONNX for the pipelines that use one (default: models/appearance_classifier.onnx)")
    ap.add_argument("--one-core", action="store_true", help="pin the process to one CPU (the per-frame budget's terms)")
    ap.add_argument("--slot-frames", type=int, default=15,
                    help="frames per decision slot in the slot replay (15 = 1 s at this stream's 15 fps)")
    ap.add_argument("--replay", type=Path, default=None,
                    help="re-score the frames saved by an earlier --json run (no pipeline is run)")
    args = ap.parse_args(argv)
    if args.slot_frames < 1:
        ap.error("--slot-frames must be at least 1")
    if args.replay is not None:
        return replay(args.replay, args.slot_frames)
    if args.one_core:
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    names = [n.strip() for n in args.pipelines.split(",") if n.strip()]
    unknown = [n for n in names if n not in PIPELINES]
    if unknown:
        ap.error(f"unknown pipeline(s) {unknown}; choose from {sorted(PIPELINES)}")
    if not 0 < args.start < args.end or args.step <= 0:
        ap.error("need 0 < --start < --end and --step > 0")
    shared = data_dir()
    scenes = args.scenes or (shared / "scenes" if shared is not None else None)
    if scenes is None or not (scenes / "boxes.csv").is_file():
        ap.error("no scenes folder: pass --scenes or set SKYHAND_DATA")
    boxes = ds.read_scenes(scenes)[:: max(1, args.every)]
    distances = flight_distances(args.start, args.end, args.step)
    print(f"{len(boxes)} hands × {len(distances)} frames ({args.start:g} → {args.end:g} m), pipelines {names}, "
          f"{args.num_hands} hand(s) looked for",
          file=sys.stderr, flush=True)
    results = [run_pipeline(n, boxes, distances, log_every=max(1, len(boxes) // 5),
                            lead_in=args.lead_in, appearance_model=args.appearance_model,
                            num_hands=args.num_hands) for n in names]

    print(f"\nReceding flight on the scenes: {len(boxes)} hands, {args.start:g} → {args.end:g} m, "
          f"{args.step:g} m per frame")
    print("commands read right / false-action rate / hand found, per distance band")
    header = "| pipeline | " + " | ".join(band_label(b) for b in BANDS) + " | frame p50 / p99 ms |"
    print(header)
    print("|" + "---|" * (len(BANDS) + 2))
    for r in results:
        cells = []
        for b in BANDS:
            c = r["per_band"].get(b)
            cells.append("–" if c is None else
                         f"{c['commands_read_right']:.2f} / {c['false_action_rate']:.3f} / {c['found']:.2f}")
        print(f"| {r['pipeline']} | " + " | ".join(cells) + f" | {r['frame_p50_ms']:.1f} / {r['frame_p99_ms']:.1f} |")
    for r in results:
        worst = list(r["false_actions_by_class"].items())[:5]
        if worst:
            print(f"{r['pipeline']}: false actions by shown class (read as): " + "; ".join(
                f"{c} {sum(v.values())} ({', '.join(f'{g} {k}' for g, k in v.items())})" for c, v in worst))
    for r in results:
        r["slots"] = slot_table(r["readings"], args.slot_frames)
    print_slots(results, args.slot_frames)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"hands": len(boxes), "distances": distances, "results": results},
                                        indent=2))
    kv = [f"hands={len(boxes)}"]
    for r in results:
        key = r["pipeline"].replace("-", "_")
        for b, c in r["per_band"].items():
            kv.append(f"{key}_cmd@{b}m={c['commands_read_right']}")
            kv.append(f"{key}_far@{b}m={c['false_action_rate']}")
        far = [c["false_action_rate"] for c in r["per_band"].values()]
        kv.append(f"{key}_far_max={max(far) if far else float('nan')}")
        kv.append(f"{key}_frame_p50_ms={r['frame_p50_ms']}")
        kv.append(f"{key}_frame_p99_ms={r['frame_p99_ms']}")
        kv.append(f"{key}_seconds={r['seconds']}")
        kv.extend(slot_keys(r))
    print(" ".join(kv))
    return 0


def print_slots(results: list[dict], slot_frames: int) -> None:
    print(f"\nThe commander's decisions over slots of {slot_frames} frames: command slots decided right / slots "
          "decided as a wrong command")
    print("| pipeline | " + " | ".join(band_label(b) for b in BANDS) + " |")
    print("|" + "---|" * (len(BANDS) + 1))
    for r in results:
        cells = []
        for b in BANDS:
            c = r["slots"].get(b)
            right = c and c["commands_decided_right"]
            cells.append("–" if c is None else f"{'–' if right is None else f'{right:.2f}'} / "
                         f"{c['false_action_slots']:.3f}")
        print(f"| {r['pipeline']} | " + " | ".join(cells) + " |")


def slot_keys(result: dict) -> list[str]:
    key = result["pipeline"].replace("-", "_")
    kv = [f"{key}_slot_cmd@{b}m={c['commands_decided_right']}" for b, c in result["slots"].items()]
    kv.append(f"{key}_slot_false_actions={sum(c['false_actions'] for c in result['slots'].values())}")
    kv.append(f"{key}_slot_far_max={max((c['false_action_slots'] for c in result['slots'].values()), default=0.0)}")
    return kv


def replay(path: Path, slot_frames: int) -> int:
    if not path.is_file():
        print(f"--replay: {path} not found (write one with --json)", file=sys.stderr)
        return 2
    saved = json.loads(path.read_text())
    results = [r for r in saved["results"] if "readings" in r]
    if not results:
        print(f"{path}: no per-frame readings (written by an older receding.py?)", file=sys.stderr)
        return 2
    for r in results:
        r["slots"] = slot_table(r["readings"], slot_frames)
    print_slots(results, slot_frames)
    print(" ".join([f"hands={saved['hands']}", f"slot_frames={slot_frames}"]
                   + [k for r in results for k in slot_keys(r)]))
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    raise SystemExit(main())
