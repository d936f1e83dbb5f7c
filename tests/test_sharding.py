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
