import pytest

from services.vision_worker.sharding import ShardPlan


def test_single_worker_takes_everything():
    plan = ShardPlan("w1")
    assert all(plan.mine(i) for i in range(10))


def test_frames_split_between_workers_and_recover_on_loss():
    a, b = ShardPlan("a"), ShardPlan("b")
    for plan in (a, b):
        plan.on_alive("a", True)
        plan.on_alive("b", True)
    frames = range(20)
    mine_a = {i for i in frames if a.mine(i)}
    mine_b = {i for i in frames if b.mine(i)}
    assert mine_a.isdisjoint(mine_b) and mine_a | mine_b == set(frames)
    b.on_alive("a", False)
    assert all(b.mine(i) for i in frames)


def test_all_mode_and_bad_mode():
    plan = ShardPlan("a", "all")
    plan.on_alive("b", True)
    assert all(plan.mine(i) for i in range(4))
    with pytest.raises(ValueError):
        ShardPlan("a", "half")


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def test_a_peer_whose_gestures_stop_loses_its_frames_until_it_answers_again():
    """A hung worker, or one whose link was cut, keeps its liveliness token for the whole lease: what it does tells."""
    clock = Clock()
    a = ShardPlan("a", stall_s=0.3, grace_s=1.0, clock=clock)
    a.on_alive("b", True)
    assert a.taking_part == ["a", "b"]  # just joined: time to answer
    a.on_result("b")
    clock.t += 0.25
    assert a.taking_part == ["a", "b"] and not all(a.mine(i) for i in range(4))
    clock.t += 0.1  # 0.35 s since b's last gesture
    assert a.taking_part == ["a"] and all(a.mine(i) for i in range(4))
    assert a.peers == ["a", "b"]  # its token is still there
    a.on_result("b")
    assert a.taking_part == ["a", "b"]
    clock.t += 5.0
    assert a.taking_part == ["a"]  # no frames for a while: each worker takes all until the others answer
    a.on_alive("b", False)
    a.on_alive("b", True)
    assert a.taking_part == ["a", "b"]  # back with a new token: a new grace


def test_a_peer_that_never_answers_leaves_after_its_grace_and_stall_detection_can_be_off():
    clock = Clock()
    a = ShardPlan("a", stall_s=0.3, grace_s=1.0, clock=clock)
    off = ShardPlan("a", stall_s=None, clock=clock)
    for plan in (a, off):
        plan.on_alive("b", True)
    clock.t += 1.5
    assert a.taking_part == ["a"]
    assert off.taking_part == ["a", "b"]


def test_the_placement_keeps_the_companions_worker_off_the_frames_until_recognition_moves_there():
    from services.vision_worker.placed import PlacedPlan

    clock = Clock()
    plans = {w: PlacedPlan(w, ShardPlan(w, clock=clock), clock=clock) for w in ("edge-a", "edge-b", "onboard")}
    for plan in plans.values():
        for w in plans:
            plan.on_alive(w, True)
    frames = range(30)

    def taken(worker: str) -> set[int]:
        return {i for i in frames if plans[worker].mine(i)}

    def answers(worker: str) -> None:  # a gesture of ``worker``'s reaches every worker
        for plan in plans.values():
            plan.on_result(worker)

    for plan in plans.values():
        plan.on_placement(False, ["onboard"])
    clock.t += 1.5  # past the grace of joining: only those who answer take part
    answers("edge-a")
    answers("edge-b")
    assert taken("onboard") == set()
    assert taken("edge-a").isdisjoint(taken("edge-b")) and taken("edge-a") | taken("edge-b") == set(frames)
    for plan in plans.values():
        plan.on_placement(True, ["onboard"])
    answers("onboard")  # reading every frame now: the edge's workers keep their split between the two of them
    # On board: the companion's worker reads every frame; the edge's go on with theirs, which measure the link.
    assert taken("onboard") == set(frames) and taken("edge-a") | taken("edge-b") == set(frames)
    assert taken("edge-a").isdisjoint(taken("edge-b"))
    clock.t += 3.5  # no placement heard for longer than placement_s: split between all three as before
    for w in plans:
        answers(w)
    assert len(taken("onboard")) == 10 and taken("onboard") | taken("edge-a") | taken("edge-b") == set(frames)
