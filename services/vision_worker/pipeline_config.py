"""The recognition pipelines by name (no MediaPipe import, so command lines and settings can list them)."""

from __future__ import annotations

from typing import Any, Literal, get_args

# HandPipeline's keyword arguments, which differ in type from one to the next.
PipelineOptions = dict[str, Any]
PipelineName = Literal["whole-frame", "tracking", "long-range", "long-range-appearance"]

# The recognition pipelines, by the name configuration uses (`vision_worker.pipeline`, `skyhand eval range
# --pipeline`): keyword arguments of HandPipeline. docs/numbers.md has the range figures of each.
# Every pipeline checks the commands it reads from landmarks against the hand's pixels (HandPipeline's
# appearance_check): a command the appearance classifier gives under 30 % is not a command. And in every pipeline a
# hand under 48 px needs a score of 0.9 to count as a command (small_hand_floor): a hand too small to read gives
# no command rather than a wrong one.
# While a hand of 48 px or more is in view, frames are read alternately as taken and mirrored, and each hand's
# reading (landmark classifier and appearance check) is pooled with the other view's on the frame before (two_views,
# services/vision_worker/views.py). The check's 0.3 is the most accurate level, with the views pooled, that makes no
# more false actions on the training photos than the 0.2 of one view did (docs/numbers.md, "Recognition").
_CHECKED: PipelineOptions = {"appearance_check": 0.3, "small_hand_floor": 0.9, "two_views": True}
# With ROI tracking the landmarker follows the tracked hand in its window from frame to frame, without a palm
# detection (HandPipeline's follow_in_window, on by default; services/vision_worker/window_landmarks.py).
_TRACKING: PipelineOptions = {**_CHECKED, "roi_tracking": True}
# A found hand is tracked in a window of 4x its size: the palm detector sees the window at 192 px, and in a window of
# 6x a 46-69 px hand (2-3 m) is about 32 px there and read right less often; at 3x some near hands were missed on
# most frames (docs/numbers.md, "Long range").
_LONG_RANGE: PipelineOptions = {**_TRACKING, "person_search": True, "roi_scale": 4.0, "roi_min_side": 160}
PIPELINES: dict[str, PipelineOptions] = {
    # The palm detector on the whole (downscaled) frame, every frame: the common MediaPipe set-up.
    "whole-frame": {**_CHECKED, "roi_tracking": False},
    # + a window around the tracked hand at full resolution, and 256 px search tiles while nothing is tracked.
    "tracking": _TRACKING,
    # + person-first search: pose tiles find the body, the hand is searched in an upscaled window at the wrist.
    "long-range": _LONG_RANGE,
    # + the appearance classifier fused in for hands under 48 px, and a visual (CSRT) tracker that keeps a small
    # hand's box once the detector loses it, so the appearance classifier can still read it.
    # Hands under 32 px (their landmarks' longer side) are not followed here: following every hand found more of
    # them, and their pixels, fused in, then read backs of victory signs, rock and three-finger hands as commands
    # (false actions at 4 and 8 m on the range protocol; at 4 m from 28 px down). From 32 px, 3 m hands (about
    # 38 px) are followed, and read right more often than when found afresh every frame (docs/numbers.md).
    "long-range-appearance": {**_LONG_RANGE, "appearance": True, "visual_tracking": True, "follow_min_px": 32.0},
}
DEFAULT_PIPELINE: PipelineName = "tracking"
if set(get_args(PipelineName)) != set(PIPELINES):  # the settings' type and the table must name the same pipelines
    raise RuntimeError("PipelineName and PIPELINES disagree")


def pipeline_options(name: str) -> PipelineOptions:
    try:
        return dict(PIPELINES[name])
    except KeyError:
        raise ValueError(f"unknown pipeline {name!r}; choose one of {', '.join(PIPELINES)}") from None
