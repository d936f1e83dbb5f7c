import pytest

from services.commander.mapping import DEFAULT_MAP, MapError, load_map
from services.commander.policy import CommandPolicy
from services.commander.voting import Decision, DecisionWindow, Vote
from shared.messages import Action, FlightState
from shared.safety import RateLimiter

LANDED, FLYING = FlightState.LANDED, FlightState.FLYING


def votes(pairs, start=0):
    return [Vote(frame_seq=start + i, gesture=g, score=s, stamp_ns=1000 + i, received_ns=2000 + i)
            for i, (g, s) in enumerate(pairs)]


def decide(pairs, **kw):
    window = DecisionWindow(**kw)
    for v in votes(pairs):
        window.add(v)
    return window.close()


def test_clear_majority_wins():
    d = decide([("fist", 0.9)] * 8 + [("other", 0.9)] * 2)
    assert d.gesture == "fist" and d.votes == 10 and d.share == pytest.approx(0.8)
    assert d.newest_stamp_ns == 1009 and d.last_received_ns == 2009


def test_split_slot_is_unclear():
    d = decide([("fist", 0.9)] * 5 + [("victory", 0.9)] * 5)
    assert d.gesture is None and "won only 50%" in d.reason


def test_unsure_frames_count_against_the_winner():
    d = decide([("fist", 0.9)] * 3 + [("fist", 0.3)] * 7, confidence_floor=0.6)
    assert d.gesture is None


def test_too_few_frames():
    assert decide([("fist", 0.99)] * 2, min_votes=3).gesture is None


def test_a_frame_votes_once_even_from_two_workers():
    window = DecisionWindow(min_votes=1)
    for v in votes([("fist", 0.9)] * 3):
        window.add(v)
        window.add(Vote(v.frame_seq, "victory", 0.99, v.stamp_ns, v.received_ns))
    assert len(window) == 3
    assert window.close().gesture == "fist"
    assert len(window) == 0


def test_default_map_vocabulary():
    m = load_map()
    assert m.command_for("thumbs_up", LANDED).action is Action.TAKEOFF
    assert m.command_for("thumbs_up", FLYING).name == "back"
    assert m.command_for("thumbs_up", FLYING).velocity_mps == (-0.5, 0.0, 0.0)
    assert m.command_for("fist", FLYING).action is Action.LAND
    assert m.command_for("open_palm", FLYING).action is Action.HOVER
    forward = m.command_for("victory", FLYING)
    assert forward.action is Action.MOVE and forward.velocity_mps == (0.5, 0.0, 0.0)
    assert m.command_for("point_left_user", FLYING).velocity_mps == (0.0, 0.5, 0.0)
    assert m.command_for("point_right_user", FLYING).velocity_mps == (0.0, -0.5, 0.0)
    assert m.command_for("thumbs_down", FLYING).velocity_mps == (0.0, 0.0, -0.4)
    for rejected in ("other", "none"):
        assert m.command_for(rejected, FLYING) is None


def test_map_errors_are_clear(tmp_path):
    bad = tmp_path / "m.yaml"
    bad.write_text("commands: {fist: somersault}\n")
    with pytest.raises(MapError, match="unknown command 'somersault'"):
        load_map(bad)
    with pytest.raises(MapError, match="not found"):
        load_map(tmp_path / "missing.yaml")
    bad.write_text("gestures: {fist: land}\n")  # the section is called `commands`
    with pytest.raises(MapError, match="commands: Field required"):
        load_map(bad)
    assert DEFAULT_MAP.is_file()


def test_user_map_is_used(tmp_path):
    custom = tmp_path / "m.yaml"
    custom.write_text("speed_mps: 1.0\ncommands: {fist: forward}\n")
    assert load_map(custom).command_for("fist", FLYING).velocity_mps == (1.0, 0.0, 0.0)


def decision(gesture):
    return Decision(gesture, 10, 1.0, 0.9, "test")


def test_policy_takeoff_is_latched_until_released():
    policy = CommandPolicy(load_map(), slot_s=1.0)
    assert policy.on_slot(decision("thumbs_up"), LANDED).spec.name == "takeoff"
    # still showing thumbs up while climbing and once airborne: no "up"
    assert policy.on_slot(decision("thumbs_up"), FlightState.TAKING_OFF) is None
    assert policy.on_slot(decision("thumbs_up"), FLYING) is None
    assert policy.on_slot(decision("none"), FLYING) is None
    assert policy.on_slot(decision("thumbs_up"), FLYING).spec.name == "back"


def test_policy_moves_repeat_and_stop_with_hold():
    policy = CommandPolicy(load_map(), slot_s=1.0, move_overlap=1.2)
    first = policy.on_slot(decision("victory"), FLYING)
    assert first.spec.name == "forward" and first.duration_s == pytest.approx(1.2)
    assert policy.on_slot(decision("victory"), FLYING).spec.name == "forward"
    assert policy.on_slot(decision(None), FLYING).spec.name == "hold"
    assert policy.on_slot(decision(None), FLYING) is None


def test_policy_rejection_never_moves():
    policy = CommandPolicy(load_map())
    for state in (LANDED, FLYING):
        assert policy.on_slot(decision("other"), state) is None
        assert policy.on_slot(decision("none"), state) is None


def test_policy_moves_wait_until_flying_but_a_land_does_not():
    """A take-off through an autopilot climbs for seconds: a move shown meanwhile is not sent (the agent would refuse
    it), and a fist still lands."""
    policy = CommandPolicy(load_map())
    for state in (FlightState.TAKING_OFF, FlightState.LANDING, FlightState.RETURNING):
        assert policy.on_slot(decision("victory"), state) is None, state
    assert policy.on_slot(decision("fist"), FlightState.TAKING_OFF).spec.name == "land"
    assert policy.on_slot(decision("victory"), FLYING).spec.name == "forward"


def test_policy_nothing_moves_on_the_ground():
    policy = CommandPolicy(load_map())
    assert policy.on_slot(decision("victory"), LANDED) is None
    assert policy.on_slot(decision("fist"), LANDED) is None


def test_rate_limiter_caps_per_second():
    limiter = RateLimiter(10)
    sent = sum(limiter.allow(i * 10_000_000) for i in range(100))  # 100 tries within one second
    assert sent == 10
    assert limiter.allow(1_000_000_000)


def test_early_stop_holds_before_the_slot_ends_and_the_slot_does_not_restart_it():
    policy = CommandPolicy(load_map(), slot_s=1.0, early_stop_frames=3)
    assert policy.on_slot(decision("victory"), FLYING).spec.name == "forward"
    assert policy.on_vote("victory") is None
    assert policy.on_vote("none") is None
    assert policy.on_vote("victory") is None  # one frame of the gesture again resets the count
    assert policy.on_vote("none") is None
    assert policy.on_vote("unclear") is None
    assert policy.on_vote("none").name == "hold"
    assert policy.on_vote("none") is None  # only once
    # the slot that closes now was mostly victory: it must not send the drone off again
    assert policy.on_slot(decision("victory"), FLYING) is None
    assert policy.on_slot(decision("victory"), FLYING).spec.name == "forward"


def test_early_stop_only_for_moves():
    policy = CommandPolicy(load_map(), early_stop_frames=2)
    policy.on_slot(decision("open_palm"), FLYING)
    assert [policy.on_vote("none") for _ in range(4)] == [None] * 4


def near_votes(pairs, distance_m):
    return [Vote(frame_seq=i, gesture=g, score=s, stamp_ns=1000 + i, received_ns=2000 + i, distance_m=distance_m)
            for i, (g, s) in enumerate(pairs)]


def decide_near(pairs, distance_m, **kw):
    window = DecisionWindow(near_share=0.4, near_range_m=4.0, **kw)
    for v in near_votes(pairs, distance_m):
        window.add(v)
    return window.close()


def test_near_operator_lower_share_decides_the_only_command():
    slot = [("victory", 0.95)] * 6 + [("other", 0.8)] * 5 + [("none", 0.0)] * 4  # 40 % victory
    near = decide_near(slot, 2.5)
    assert near.gesture == "victory" and "the only command" in near.reason
    assert near.share == pytest.approx(0.4)
    # The same slot farther out, without an estimate, or with the near rule off: the majority rule holds.
    assert decide_near(slot, 4.5).gesture is None
    assert decide_near(slot, None).gesture is None
    assert decide(slot).gesture is None


def test_near_rule_needs_the_share_and_gives_way_to_a_second_command():
    assert decide_near([("victory", 0.95)] * 5 + [("none", 0.0)] * 10, 2.0).gesture is None  # 33 %
    # A second command read confidently: no near decision, and the majority rule finds none either.
    mixed = [("victory", 0.95)] * 7 + [("pointing_up", 0.9)] + [("other", 0.8)] * 7
    assert decide_near(mixed, 2.0).gesture is None
    # Unsure readings of another command do not count against it.
    unsure = [("victory", 0.95)] * 7 + [("pointing_up", 0.3)] * 3 + [("other", 0.8)] * 5
    assert decide_near(unsure, 2.0).gesture == "victory"
    # Rejection shapes are never decided by the near rule; their majority still is.
    assert decide_near([("other", 0.9)] * 7 + [("none", 0.0)] * 8, 2.0).gesture is None
    assert decide_near([("other", 0.9)] * 10 + [("none", 0.0)] * 5, 2.0).gesture == "other"


def test_near_rule_uses_the_median_estimate_of_the_slot():
    window = DecisionWindow(near_share=0.4, near_range_m=4.0)
    slot = [("victory", 0.95)] * 6 + [("other", 0.8)] * 9
    for i, (g, s) in enumerate(slot):
        # One far outlier among near estimates, and frames without a hand, do not move the median past 4 m.
        d = 9.0 if i == 0 else (None if i % 5 == 0 else 3.0)
        window.add(Vote(i, g, s, 1000 + i, 2000 + i, d))
    assert window.close().gesture == "victory"


def test_near_rule_settings_are_checked():
    with pytest.raises(ValueError):
        DecisionWindow(min_share=0.6, near_share=0.7)
    with pytest.raises(ValueError):
        DecisionWindow(near_share=0.4, near_range_m=-1.0)


def test_commander_settings_give_the_near_rule_and_check_it():
    from services.commander.main import CommanderSettings

    window = CommanderSettings().decision_window(["other", "none", "rock"])
    assert window.near_share == 0.4 and window.near_range_m == 4.5 and "rock" in window.non_commands
    assert CommanderSettings(near_share=None).decision_window().near_share is None
    with pytest.raises(ValueError, match="near_share"):
        CommanderSettings(near_share=0.7)


@pytest.mark.parametrize("pairs, more, settled", [
    ([("fist", 0.9)] * 9, 6, "fist"),  # 9 of at most 15: 60 %, and no other can reach 9
    ([("fist", 0.9)] * 9, 7, None),  # 9 of 16 could end under 60 %
    ([("fist", 0.9)] * 9 + [("peace", 0.9)] * 3, 0, "fist"),
    ([("fist", 0.9)] * 6 + [("peace", 0.9)] * 4, 3, None),  # the runner-up could still catch up
    ([("other", 0.9)] * 12, 0, None),  # no command: decided at the slot's end as ever
    ([("fist", 0.9)] * 2, 0, None),  # under min_votes
    ([("fist", 0.5)] * 12, 0, None),  # under the floor: unclear votes
])
def test_a_slot_is_settled_only_when_no_vote_to_come_can_change_its_command(pairs, more, settled):
    window = DecisionWindow()
    for v in votes(pairs):
        window.add(v)
    assert window.settled(more) == settled
    if settled is not None:  # what the slot's end would decide with the worst votes still to come
        for v in votes([("peace", 0.9)] * more, start=100):
            window.add(v)
        assert window.close().gesture == settled
