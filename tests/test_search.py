import pytest

from services.vision_worker.roi import SearchSchedule, search_tiles


def test_tiles_cover_the_frame_and_stay_inside():
    tiles = search_tiles((1280, 720), 384)
    assert len(tiles) == 8
    for t in tiles:
        assert t.w == t.h == 384
        assert 0 <= t.x <= 1280 - 384 and 0 <= t.y <= 720 - 384
    for x in range(0, 1280, 8):
        for y in range(0, 720, 8):
            assert any(t.x <= x < t.x + t.w and t.y <= y < t.y + t.h for t in tiles), (x, y)
    # the centre of the frame is searched first
    first = tiles[0]
    assert first.x <= 640 <= first.x + first.w and first.y <= 360 <= first.y + first.h


def test_tile_larger_than_the_frame_is_cut_to_it():
    assert [(t.w, t.h) for t in search_tiles((300, 200), 384)] == [(200, 200), (200, 200)]
    with pytest.raises(ValueError):
        search_tiles((1280, 720), 0)


def test_schedule_alternates_whole_frame_and_every_tile():
    schedule = SearchSchedule((1280, 720), tile_side=384, whole_every=3)
    plan = [schedule.next() for _ in range(12)]
    assert [w is None for w in plan] == [True, False, False] * 4
    assert len({(w.x, w.y) for w in plan if w is not None}) == 8
    off = SearchSchedule((1280, 720), tile_side=0)
    assert all(off.next() is None for _ in range(5))


def test_person_first_schedule_alternates_pose_and_hand_tiles():
    schedule = SearchSchedule((1280, 720), tile_side=256, whole_every=3, pose_tile_side=320)
    steps = [schedule.next_step() for _ in range(9)]
    assert [(s.kind, s.window is None) for s in steps[:3]] == [("hand", True), ("pose", False), ("hand", False)]
    assert [s.kind for s in steps] == ["hand", "pose", "hand"] * 3
    pose_windows = [s.window for s in steps if s.kind == "pose"]
    assert all(w is not None and w.w == w.h == 320 for w in pose_windows)
    # the pose tiles rotate, centre first
    assert len({(w.x, w.y) for w in pose_windows}) == 3
    first = pose_windows[0]
    assert first.x <= 640 <= first.x + first.w and first.y <= 360 <= first.y + first.h
    # next() still gives only hand passes
    hand_only = SearchSchedule((1280, 720), tile_side=256, pose_tile_side=320)
    assert all(w is None or w.w == 256 for w in (hand_only.next() for _ in range(12)))


def test_pose_steps_can_be_skipped_and_their_rotation_waits():
    schedule = SearchSchedule((1280, 720), tile_side=256, whole_every=3, pose_tile_side=320)
    free = SearchSchedule((1280, 720), tile_side=256, whole_every=3, pose_tile_side=320)
    skipped = [schedule.next_step(pose=False) for _ in range(6)]
    assert [s.kind for s in skipped] == ["hand"] * 6
    assert [s.window is None for s in skipped] == [True, False, False, True, False, False]
    # The pose rotation starts where it was left: the centre tile first.
    assert [s.kind for s in (schedule.next_step() for _ in range(3))] == ["hand", "pose", "hand"]
    first_pose = next(s for s in (free.next_step() for _ in range(3)) if s.kind == "pose")
    schedule.reset()
    resumed = [schedule.next_step() for _ in range(3)]
    assert resumed[1].kind == "pose" and resumed[1].window != first_pose.window  # the second pose tile
    pose_only = SearchSchedule((1280, 720), tile_side=0, pose_tile_side=320)
    assert [(s.kind, s.window) for s in (pose_only.next_step(pose=False) for _ in range(3))] == [("hand", None)] * 3


def test_every_other_time_round_the_search_reads_the_mirror_image():
    schedule = SearchSchedule((1280, 720), tile_side=256, whole_every=3)
    steps = [schedule.next_step() for _ in range(3 * 2 * len(schedule.tiles))]
    whole = [s.mirrored for s in steps if s.window is None]
    assert whole[:4] == [False, True, False, True]
    tiles = [s for s in steps if s.window is not None]
    first, second = tiles[: len(schedule.tiles)], tiles[len(schedule.tiles): 2 * len(schedule.tiles)]
    assert [s.window for s in first] == [s.window for s in second] == schedule.tiles  # the same tiles, in turn
    assert not any(s.mirrored for s in first) and all(s.mirrored for s in second)
    person_first = SearchSchedule((1280, 720), tile_side=256, whole_every=3, pose_tile_side=320)
    assert not any(s.mirrored for s in (person_first.next_step() for _ in range(60)) if s.kind == "pose")
