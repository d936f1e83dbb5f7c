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
