"""The commander's settings: the slot vote, the early stop, the rate cap, the range guard and the range recovery."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.commander.recovery import RangeRecovery
from services.commander.voting import DecisionWindow
from shared.vocabulary import NON_COMMANDS


class CommanderSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    slot_s: float = Field(1.0, gt=0.05, le=10.0, description="decision slot (the paper uses 1 s)")
    confidence_floor: float = Field(0.6, ge=0.0, le=1.0)
    min_share: float = Field(0.6, gt=0.0, le=1.0)
    near_share: float | None = Field(
        0.4, gt=0.0, le=1.0, description="share of a slot's frames that decides its only command while the "
        "operator is estimated within near_range_m (null: min_share everywhere)")
    near_range_m: float = Field(4.5, ge=0.0, description="the farthest the operator may be (median of the slot's "
                                "estimates) for near_share to apply")
    min_votes: int = Field(3, ge=1)
    early_stop_frames: int = Field(6, ge=0, description="frames without the moving gesture that stop a move "
                                   "before the slot ends (0: only at slot ends)")
    decide_when_settled: bool = Field(
        True, description="send a slot's command as soon as its votes settle it (no frame still to come could "
        "change it) rather than at the slot's end; false: at the end, as the paper's slots")
    max_rate_hz: int = Field(10, ge=1, le=50)
    ttl_ms: int = Field(500, ge=50)
    max_gesture_age_s: float = Field(0.5, gt=0.0)
    map_path: Path | None = None
    max_range_m: float | None = Field(
        7.0, gt=0.0, description="refuse moves away from the operator once they are estimated this far away "
        "(the distance recognition still holds; docs/numbers.md); null: no limit")
    recover_after_s: float | None = Field(
        5.0, ge=0.0, description="fly back towards the operator once the drone is recover_beyond_m or more from "
        "them and no command has been understood for this long (docs/safety.md); null: never")
    recover_beyond_m: float = Field(7.0, gt=0.0, description="distance from the operator (the vehicle's position) "
                                    "at which an unclear spell starts the approach")
    recover_to_m: float = Field(4.5, gt=0.0, description="the approach ends (hold) within this distance")

    @model_validator(mode="after")
    def _near_share_not_above_min_share(self) -> CommanderSettings:
        if self.near_share is not None and self.near_share > self.min_share:
            raise ValueError(f"near_share ({self.near_share}) must not exceed min_share ({self.min_share})")
        return self

    @model_validator(mode="after")
    def _recovery_ends_nearer_than_it_starts(self) -> CommanderSettings:
        if self.recover_after_s is not None and self.recover_to_m >= self.recover_beyond_m:
            raise ValueError(f"recover_to_m ({self.recover_to_m}) must be below recover_beyond_m "
                             f"({self.recover_beyond_m})")
        return self

    def range_recovery(self, speed_mps: float) -> RangeRecovery | None:
        """The approach these settings describe (None: off), flying at the gesture map's speed."""
        if self.recover_after_s is None:
            return None
        return RangeRecovery(self.recover_beyond_m, self.recover_after_s, self.recover_to_m, speed_mps)

    def decision_window(self, non_commands: Iterable[str] = NON_COMMANDS) -> DecisionWindow:
        """The slot vote these settings describe; ``non_commands``: the gesture map's rejection list."""
        return DecisionWindow(self.confidence_floor, self.min_share, self.min_votes, near_share=self.near_share,
                              near_range_m=self.near_range_m, non_commands=non_commands)
