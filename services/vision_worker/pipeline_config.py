"""The recognition pipelines by name: each a composition of finding and reading stages (no MediaPipe import, so
command lines and settings can list them). docs/numbers.md has the figures behind each choice."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

from services.vision_worker import roi

PipelineName = Literal["whole-frame", "tracking", "long-range", "long-range-appearance"]


class PipelineSpec(BaseModel):
    """Which stages a pipeline is made of, and their parameters (services/vision_worker/pipeline.py builds it).

    The defaults are the bare landmark pipeline: tracking with search tiles, the landmark classifier alone."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # -- finding hands (services/vision_worker/finding.py) --
    min_hand_detection_confidence: float = 0.5
    min_hand_presence_confidence: float = 0.5
    min_tracking_confidence: float = 0.5
    # False: the palm detector on the whole frame, every frame. True: a window around the tracked hand, and while
    # none is tracked the search schedule (the whole frame and full-resolution tiles, roi.SearchSchedule).
    roi_tracking: bool = True
    roi_scale: float = Field(roi.DEFAULT_SCALE, gt=0)  # the tracking window's side, in hand sides
    roi_min_side: int = Field(roi.DEFAULT_MIN_SIDE, gt=0)
    search_tile_side: int = 256
    # A frame wider than this (or taller than 9/16 of it) is searched at 1/2, 1/4 or 1/8 of its size, whichever
    # first fits (frame_images.py); the tracked window is read at full size whatever this is.
    search_width: int = Field(1280, ge=16, le=8192)
    track_grace_frames: int = Field(2, ge=0)  # missed frames before a track is given up
    # The landmarker follows a tracked hand in an anchored window (VIDEO mode) from this size of hand on; smaller
    # ones are read afresh in a re-centred window every frame.
    follow_in_window: bool = True
    follow_min_px: float = 0.0
    other_hand_look_frames: int = Field(10, ge=1)  # every n-th read of the window looks for more hands
    # Person-first search (with roi_tracking): pose tiles find the body, the hand is looked for at its wrists.
    person_search: bool = False
    pose_task_path: Path | None = None
    pose_tile_side: int = 320
    person_window_min_side: int = 160
    hand_window_min_side: int = 64
    near_pose_pause_frames: int = Field(15, ge=0)  # search frames without pose passes after a near hand is lost
    # A visual tracker keeps the box of a lost small hand for the appearance classifier (with appearance).
    visual_tracking: bool = False

    # -- reading hands (services/vision_worker/reading.py) --
    # Near hands read alternately as taken and mirrored, each reading pooled with the other view's.
    two_views: bool = False
    # The appearance classifier fused in for small hands: True loads models/appearance_classifier.onnx, a path that
    # file.
    appearance: bool | Path = False
    # A command read from landmarks whose pixels the appearance classifier gives less than this is `other` (0: off).
    appearance_check: float = Field(0.0, ge=0)
    landmark_weight_at_0px: float = Field(0.5, ge=0, le=1)  # the landmarks' say in the fusion for a vanishing hand
    landmarks_only_px: float = Field(48.0, gt=0)  # from this size on a hand is read by its landmarks alone
    appearance_floor: float = 0.9  # the appearance classifier's confidence floor
    read_pose_guesses: bool = False  # also read by appearance the boxes the pose alone puts at the wrists
    appearance_scales: tuple[float, ...] = (1.0,)  # sizes a box without landmarks is read at, around its own
    back_of_hand_rule: bool = True  # FRONT_ONLY gestures count only with the palm towards the camera
    # A command counts only where the hand has that command's own shape (shape_rules.CommandShapes): shapes that no
    # training row shows become `other` (docs/numbers.md, "Shapes it has never seen").
    shape_rule: bool = True
    small_hand_floor: float = 0.0  # a hand under landmarks_only_px needs this score to command

    def replace(self, **changes: Any) -> PipelineSpec:
        """This composition with some choices changed (checked like any other)."""
        return PipelineSpec.model_validate({**self.model_dump(), **changes})

    @property
    def follows_in_window(self) -> bool:
        return self.follow_in_window and self.roi_tracking

    @property
    def searches_for_person(self) -> bool:
        return self.person_search and self.roi_tracking

    @property
    def fuses_appearance(self) -> bool:
        return bool(self.appearance)

    @property
    def needs_appearance(self) -> bool:
        return self.fuses_appearance or self.appearance_check > 0


# Every pipeline checks landmark commands against the hand's pixels, needs a sure reading of a small hand to command,
# and reads near hands in two views: the most accurate set that makes no more false actions on the training photos.
_CHECKED = PipelineSpec(appearance_check=0.3, small_hand_floor=0.9, two_views=True)
# A window of 4x the hand at 160 px or more: in 6x a 2-3 m hand is too small for the detector, in 3x near ones slip.
_LONG_RANGE = _CHECKED.replace(person_search=True, roi_scale=4.0, roi_min_side=160)
PIPELINES: dict[str, PipelineSpec] = {
    # The palm detector on the whole (downscaled) frame, every frame: the common MediaPipe set-up.
    "whole-frame": _CHECKED.replace(roi_tracking=False),
    # + the tracked hand followed in a window at full resolution, search tiles while nothing is tracked.
    "tracking": _CHECKED,
    # + person-first search: pose tiles find the body, the hand is searched in an upscaled window at the wrist.
    "long-range": _LONG_RANGE,
    # + pixels fused in for small hands and a visual tracker for a lost one; hands under 32 px are read afresh, as
    # following them read more non-commands as commands.
    "long-range-appearance": _LONG_RANGE.replace(appearance=True, visual_tracking=True, follow_min_px=32.0),
}
DEFAULT_PIPELINE: PipelineName = "tracking"
if set(get_args(PipelineName)) != set(PIPELINES):  # the settings' type and the table must name the same pipelines
    raise RuntimeError("PipelineName and PIPELINES disagree")


def pipeline_spec(name: str, **changes: Any) -> PipelineSpec:
    """The named pipeline, with some choices changed."""
    try:
        spec = PIPELINES[name]
    except KeyError:
        raise ValueError(f"unknown pipeline {name!r}; choose one of {', '.join(PIPELINES)}") from None
    return spec.replace(**changes) if changes else spec
