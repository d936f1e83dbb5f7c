"""Temporal voting over one decision slot (the paper's 1 s slots; the length is the caller's)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass


@dataclass(frozen=True)
class Vote:
    frame_seq: int
    gesture: str
    score: float
    stamp_ns: int
    received_ns: int


@dataclass(frozen=True)
class Decision:
    """``gesture`` is None when the slot was unclear; ``reason`` says why, for logs and tests."""

    gesture: str | None
    votes: int
    share: float
    mean_score: float
    reason: str
    newest_stamp_ns: int = 0
    last_received_ns: int = 0


class DecisionWindow:
    """Collects one vote per frame and decides by confident majority.

    A vote under ``confidence_floor`` still counts in the total, so a slot of mostly unsure frames
    is unclear rather than decided by its few confident ones.
    """

    def __init__(self, confidence_floor: float = 0.6, min_share: float = 0.6, min_votes: int = 3) -> None:
        if not 0.0 <= confidence_floor <= 1.0 or not 0.0 < min_share <= 1.0 or min_votes < 1:
            raise ValueError("confidence_floor in [0,1], min_share in (0,1], min_votes >= 1")
        self.confidence_floor = confidence_floor
        self.min_share = min_share
        self.min_votes = min_votes
        self._votes: dict[int, Vote] = {}

    def add(self, vote: Vote) -> None:
        # Two workers may process the same frame: a frame votes once.
        self._votes.setdefault(vote.frame_seq, vote)

    def __len__(self) -> int:
        return len(self._votes)

    def close(self) -> Decision:
        """Decide on the slot's votes and start an empty slot."""
        votes, self._votes = list(self._votes.values()), {}
        if len(votes) < self.min_votes:
            return Decision(None, len(votes), 0.0, 0.0, f"only {len(votes)} frames (< {self.min_votes})")
        newest = max(v.stamp_ns for v in votes)
        last_received = max(v.received_ns for v in votes)
        confident = [v for v in votes if v.score >= self.confidence_floor]
        if not confident:
            return Decision(None, len(votes), 0.0, 0.0, "no confident frame", newest, last_received)
        gesture, count = Counter(v.gesture for v in confident).most_common(1)[0]
        share = count / len(votes)
        mean = sum(v.score for v in confident if v.gesture == gesture) / count
        if share < self.min_share:
            return Decision(None, len(votes), share, mean,
                            f"{gesture!r} won only {share:.0%} of {len(votes)} frames", newest, last_received)
        return Decision(gesture, len(votes), share, mean, "clear majority", newest, last_received)
