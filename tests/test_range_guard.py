"""The commander's range guard (no moves away past the reliable range) and the worker's distance estimate."""

from __future__ import annotations

import pytest

from services.commander.mapping import load_map
from services.commander.policy import CommandPolicy, Order
from services.commander.range_guard import RangeGuard
from services.commander.rules import RangeLimit, SlotView
from services.commander.voting import Decision
from shared.messages import FlightState, Frame, Gesture
from shared.safety import Fault, Response

FLYING = FlightState.FLYING


def decision(gesture: str | None) -> Decision:
    return Decision(gesture, 10, 1.0, 0.9, "test")


def test_guard_refuses_only_moves_away_at_the_limit() -> None:
    gmap = load_map()
    guard = RangeGuard(max_range_m=7.0, window=5)
    assert guard.estimate_m is None and not guard.refuses(gmap.spec("forward"))  # no estimate: no opinion
    for d in (7.2, 7.4, None, 7.1):
        guard.observe(d)
    assert guard.estimate_m == pytest.approx(7.2)
    assert guard.refuses(gmap.spec("forward"))
    for name in ("back", "left", "right", "up", "down", "land", "hover"):
        assert not guard.refuses(gmap.spec(name)), name


def test_guard_takes_the_median_so_one_bad_box_does_not_decide() -> None:
    gmap = load_map()
    guard = RangeGuard(max_range_m=7.0, window=5)
    for d in (5.0, 5.1, 30.0, 4.9, 5.2):  # one tiny misplaced box says 30 m
        guard.observe(d)
    assert not guard.refuses(gmap.spec("forward"))
    for d in (7.5, 7.6, 7.4):  # the window slides: the drone got far
        guard.observe(d)
    assert guard.refuses(gmap.spec("forward"))


def test_policy_stops_a_move_away_at_the_limit_and_still_comes_back() -> None:
    gmap = load_map()
    guard = RangeGuard(max_range_m=7.0, window=3)
    limit = RangeLimit(guard)
    policy = CommandPolicy(gmap, slot_s=1.0)

    def close(gesture: str) -> Order | None:
        slot = decision(gesture)
        return policy.on_slot(slot, FLYING, limit.check(SlotView(slot, gmap.command_for(gesture, FLYING), None), 0.0))

    for d in (5.0, 5.0, 5.0):
        guard.observe(d)
    assert close("victory").spec.name == "forward"
    assert policy.ruled_by is None
    for d in (7.3, 7.3, 7.3):
        guard.observe(d)
    order = close("victory")
    assert order is not None and order.spec.name == "hold"  # the running move is stopped at once
    refusal = policy.ruled_by
    assert refusal is not None and refusal.fault is Fault.RANGE_LIMIT and refusal.response is Response.REFUSE
    assert "7.3 m" in refusal.reason
    assert close("victory") is None  # still refused; already holding
    assert close("thumbs_up").spec.name == "back"
    assert policy.ruled_by is None


def test_guard_settings_are_checked() -> None:
    with pytest.raises(ValueError):
        RangeGuard(max_range_m=0.0)
    with pytest.raises(ValueError):
        RangeGuard(max_range_m=5.0, window=0)


def test_messages_carry_the_field_of_view_and_the_distance() -> None:
    frame = Frame(drone="d", seq=0, stamp_ns=1, sender="s", width=1280, height=720, jpeg=b"", publish_ns=1)
    assert frame.hfov_deg == pytest.approx(82.6)  # the Tello's camera unless the agent says otherwise
    gesture = Gesture(drone="d", seq=0, stamp_ns=1, sender="w", frame_seq=0, gesture="none", score=0.0,
                      frame_publish_ns=1, received_ns=1, publish_ns=1, worker="w")
    assert gesture.operator_distance_m is None
