"""Scores a recorded flight: commands intended vs executed, path deviation, latency per stage."""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.commander.recovery import APPROACH
from shared.messages import Command, CommandAck, Gesture, ScenarioStatus, Telemetry

# Stages in the order a frame travels through them.
STAGES = ("capture_to_publish", "transport", "decode", "landmarks", "classify", "frame_to_gesture",
          "decision", "command", "end_to_end")

# Not counted in either list: "hold" is the commander's own stop (unclear or rejected slots), "hover" the
# operator's pause between steps and "approach" the commander's flight back into recognition range
# (services/commander/recovery.py); the lists compare what the drone was asked to do and did.
IMPLICIT = frozenset({"hold", "hover", APPROACH})
# Commands no camera frame voted for: they have no capture time to measure end to end from.
UNVOTED = frozenset({APPROACH})


@dataclass
class Recording:
    telemetry: list[Telemetry] = field(default_factory=list)
    gestures: list[Gesture] = field(default_factory=list)
    commands: list[Command] = field(default_factory=list)
    acks: list[CommandAck] = field(default_factory=list)
    safety: list[tuple[int, str, str]] = field(default_factory=list)
    scenario: list[ScenarioStatus] = field(default_factory=list)


def collapse(names: Sequence[str]) -> list[str]:
    """Runs of one command are one command: 'forward' re-sent every slot is one move."""
    out: list[str] = []
    for name in names:
        if name in IMPLICIT:
            continue
        if not out or out[-1] != name:
            out.append(name)
    return out


def intended_commands(steps: Sequence[str]) -> list[str]:
    return collapse(steps)


def executed_commands(acks: Sequence[CommandAck]) -> list[str]:
    return collapse([a.name for a in sorted(acks, key=lambda a: a.received_ns) if a.accepted])


def false_actions(acks: Sequence[CommandAck], scenario: Sequence[ScenarioStatus], intended_by_step: Sequence[str]
                  ) -> list[dict]:
    """Executed commands that were not what the operator was asking for at the time.

    A command is judged against the scenario step that was running when the newest frame that voted for it
    was captured (its ``stamp_ns``), so the slot's lag does not count against it.
    """
    stamps = [s.stamp_ns for s in scenario]
    out: list[dict] = []
    for ack in acks:
        if not ack.accepted or ack.name in IMPLICIT:
            continue
        i = max(0, bisect.bisect_right(stamps, ack.stamp_ns) - 1)
        step = scenario[i].step if scenario else None
        wanted = intended_by_step[step] if step is not None and step < len(intended_by_step) else None
        if ack.name != wanted:
            out.append({"command": ack.name, "step": step, "intended": wanted})
    return out


def distance_to_polyline(point: np.ndarray, polyline: np.ndarray) -> float:
    if len(polyline) == 1:
        return float(np.linalg.norm(point - polyline[0]))
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    length2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    t = np.clip(((point - a) * ab).sum(axis=1) / length2, 0.0, 1.0)
    nearest = a + ab * t[:, None]
    return float(np.min(np.linalg.norm(point - nearest, axis=1)))


def path_deviation_cm(trajectory: Sequence[tuple[float, float, float]],
                      planned: Sequence[tuple[float, float, float]]) -> dict[str, float]:
    """Distance of every flown point from the planned path (a polyline through the waypoints)."""
    if not trajectory or not planned:
        return {"mean": math.nan, "max": math.nan, "samples": 0}
    poly = np.asarray(planned, dtype=float)
    d = np.array([distance_to_polyline(np.asarray(p, dtype=float), poly) for p in trajectory]) * 100.0
    return {"mean": round(float(d.mean()), 1), "max": round(float(d.max()), 1), "samples": len(d)}


def percentiles(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"p50": math.nan, "p99": math.nan, "n": 0}
    arr = np.asarray(values, dtype=float)
    return {"p50": round(float(np.percentile(arr, 50)), 2), "p99": round(float(np.percentile(arr, 99)), 2),
            "n": len(arr)}


def stage_latencies(rec: Recording) -> dict[str, dict[str, float]]:
    samples: dict[str, list[float]] = {s: [] for s in STAGES}
    for g in rec.gestures:
        samples["capture_to_publish"].append((g.frame_publish_ns - g.stamp_ns) / 1e6)
        samples["transport"].append((g.received_ns - g.frame_publish_ns) / 1e6)
        for stage in ("decode", "landmarks", "classify"):
            if stage in g.timings_ms:
                samples[stage].append(g.timings_ms[stage])
        samples["frame_to_gesture"].append((g.publish_ns - g.stamp_ns) / 1e6)
    for c in rec.commands:
        if c.last_gesture_received_ns:
            samples["decision"].append((c.publish_ns - c.last_gesture_received_ns) / 1e6)
    for a in rec.acks:
        samples["command"].append((a.received_ns - a.command_publish_ns) / 1e6)
        if a.name not in UNVOTED:
            samples["end_to_end"].append((a.received_ns - a.stamp_ns) / 1e6)
    return {stage: percentiles(values) for stage, values in samples.items()}


# Below this height an emulator's true position counts as on the ground.
AIRBORNE_M = 0.05


def flight_trajectory(rec: Recording) -> list[tuple[float, float, float]]:
    """Where the drone flew: the emulator's ground truth where one reported it (behind a wire protocol the agent's
    telemetry is the vehicle's own estimate, a Tello's dead reckoning), else the telemetry (the simulator's truth)."""
    truth = [s.true_position_m for s in rec.scenario if s.true_position_m is not None]
    if truth:
        return [p for p in truth if p[2] > AIRBORNE_M]
    return [t.position_m for t in rec.telemetry if t.flight_state.value != "landed"]


def print_summary(report: dict) -> None:
    print()
    print(f"Scenario {report['scenario']!r} on {report.get('vehicle', 'sim')}: "
          f"{'completed' if report['completed'] else 'NOT completed'}"
          + (f" ({report['failure']})" if report.get("failure") else ""))
    print(f"Imagery: {report['imagery']}"
          + ("  (no photo data found: gestures are landmark templates, not images)"
             if report["imagery"] == "landmark-templates" else ""))
    print(f"Commands intended: {' '.join(report['commands_intended'])}")
    print(f"Commands executed: {' '.join(report['commands_executed'])}"
          f"   [{'match' if report['commands_match'] else 'MISMATCH'}]")
    wrong = report["false_actions"]
    print(f"False actions (a command other than the one being shown): {len(wrong)}"
          + (f" {wrong}" if wrong else ""))
    dev = report["path_deviation_cm"]
    print(f"Path deviation from plan: mean {dev['mean']} cm, max {dev['max']} cm over {dev['samples']} samples")
    print(f"Flight time {report['flight_time_s']:.1f} s; frames processed {report['frames_processed']}; "
          f"refused commands {report['commands_refused']}")
    if report.get("approach_moves"):
        print(f"The commander flew the drone back into recognition range by itself: {report['approach_moves']} "
              "approach moves (docs/safety.md, row 14)")
    print()
    print(f"{'stage':<20}{'p50 ms':>10}{'p99 ms':>10}{'n':>8}")
    for stage, row in report["latency_ms"].items():
        print(f"{stage:<20}{row['p50']:>10.2f}{row['p99']:>10.2f}{row['n']:>8}")
    print("(capture_to_publish is the frame's age when its JPEG went out: behind an emulator it includes the H.264 "
          "encode, the UDP hop and the decode; decision is the commander's own time after the last vote; end_to_end "
          "runs from the capture of the newest voting frame to execution and includes waiting for the slot to close)")
