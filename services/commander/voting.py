"""Temporal voting over one decision slot (the paper's 1 s slots; the length is the caller's)."""

from __future__ import annotations

import statistics
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

from shared.vocabulary import NON_COMMANDS


@dataclass(frozen=True)
class Vote:
    frame_seq: int
    gesture: str
    score: float
    stamp_ns: int
    received_ns: int
    # How far the operator can be at most, from the hand's size (Gesture.operator_distance_max_m; None: no hand).
    distance_m: float | None = None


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

    Near the camera a lower share will do (``near_share``): for a slot whose votes put the operator within
    ``near_range_m`` (the median of their farthest estimates), and only for the one command that the slot's
    confident frames show; a slot in which a second command is read confidently falls back to the majority rule.
    There a hand's frames that miss are read as no command (the hand read as ``other``, or not found) rather
    than as another one, so insisting on ``min_share`` of them only holds the drone back; farther out,
    misreadings are as consistent as readings (docs/numbers.md, "The commander's slots near the camera").
    """

    def __init__(self, confidence_floor: float = 0.6, min_share: float = 0.6, min_votes: int = 3, *,
                 near_share: float | None = None, near_range_m: float = 0.0,
                 non_commands: Iterable[str] = NON_COMMANDS) -> None:
        if not 0.0 <= confidence_floor <= 1.0 or not 0.0 < min_share <= 1.0 or min_votes < 1:
            raise ValueError("confidence_floor in [0,1], min_share in (0,1], min_votes >= 1")
        if near_share is not None and not 0.0 < near_share <= min_share:
            raise ValueError("near_share must be in (0, min_share]")
        if near_range_m < 0.0:
            raise ValueError("near_range_m must not be negative")
        self.confidence_floor = confidence_floor
        self.min_share = min_share
        self.min_votes = min_votes
        self.near_share = near_share
        self.near_range_m = near_range_m
        self.non_commands = frozenset(non_commands)
        self._votes: dict[int, Vote] = {}

    def add(self, vote: Vote) -> None:
        # Two workers may process the same frame: a frame votes once.
        self._votes.setdefault(vote.frame_seq, vote)

    def __len__(self) -> int:
        return len(self._votes)

    def settled(self, more: int) -> str | None:
        """The command this slot decides whatever its next ``more`` votes are, if it is decided already (None: the
        votes to come could still change it, or it would decide no command). The near rule cannot change it
        either: a command with ``min_share`` of the votes is the one the near rule would take, or the majority."""
        votes = list(self._votes.values())
        counts = Counter(v.gesture for v in votes if v.score >= self.confidence_floor).most_common()
        if not counts:
            return None
        (gesture, count), runner_up = counts[0], (counts[1][1] if len(counts) > 1 else 0)
        if gesture in self.non_commands or count < self.min_votes:
            return None
        if count / (len(votes) + more) < self.min_share or runner_up + more >= count:
            return None
        return gesture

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
        near = self._near_decision(votes, confident, newest, last_received)
        if near is not None:
            return near
        gesture, count = Counter(v.gesture for v in confident).most_common(1)[0]
        share = count / len(votes)
        mean = sum(v.score for v in confident if v.gesture == gesture) / count
        if share < self.min_share:
            return Decision(None, len(votes), share, mean,
                            f"{gesture!r} won only {share:.0%} of {len(votes)} frames", newest, last_received)
        return Decision(gesture, len(votes), share, mean, "clear majority", newest, last_received)

    def _near_decision(self, votes: list[Vote], confident: list[Vote], newest: int,
                       last_received: int) -> Decision | None:
        if self.near_share is None:
            return None
        estimates = [v.distance_m for v in votes if v.distance_m is not None]
        if not estimates or statistics.median(estimates) >= self.near_range_m:
            return None
        commands = Counter(v.gesture for v in confident if v.gesture not in self.non_commands)
        if len(commands) != 1:
            return None
        gesture, count = next(iter(commands.items()))
        share = count / len(votes)
        if share < self.near_share:
            return None
        mean = sum(v.score for v in confident if v.gesture == gesture) / count
        return Decision(gesture, len(votes), share, mean,
                        f"the only command, {share:.0%} of {len(votes)} frames, operator within "
                        f"{self.near_range_m:g} m", newest, last_received)
