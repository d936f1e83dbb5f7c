"""The long-range pipeline (person-first search) on the shared scenes rescaled to 8 m by the range protocol."""

from __future__ import annotations

import math

import pytest

from shared.config import REPO_ROOT, data_dir

DATA = data_dir()
SCENES = DATA / "scenes" if DATA else None
TASKS = [REPO_ROOT / "models" / name for name in ("hand_landmarker.task", "pose_landmarker_full.task")]

if SCENES is None or not (SCENES / "boxes.csv").is_file():
    pytest.skip("shared data not found (set SKYHAND_DATA): scenes/", allow_module_level=True)
if not all(t.is_file() for t in TASKS):
    pytest.skip("models missing: run `make models`", allow_module_level=True)

from offline import dataset as ds  # noqa: E402
from offline.evaluate import range_samples  # noqa: E402
from services.vision_worker.pipeline import HandPipeline  # noqa: E402
from services.vision_worker.pipeline_config import PIPELINES, pipeline_spec  # noqa: E402

DISTANCE_M = 8.0
FRAMES = 12  # well under half a decision slot at 30 fps


def found_at_box(pipe: HandPipeline, jpeg: bytes, centre: tuple[float, float], box_h: float) -> bool:
    pipe.reset()
    for _ in range(FRAMES):
        result = pipe.process_jpeg(jpeg)
    return any(math.hypot(h.box_px[0] + h.box_px[2] / 2 - centre[0], h.box_px[1] + h.box_px[3] / 2 - centre[1])
               < max(box_h, 8.0) for h in result.hands)


def test_person_first_search_finds_more_small_hands_than_tiles_alone() -> None:
    scenes = ds.read_scenes(SCENES)[::7][:24]
    frames = [(f.jpeg, f.centre, f.box_px[3]) for f in range_samples(scenes, [DISTANCE_M])]
    assert len(frames) == len(scenes)
    counts = {}
    for name in ("tracking", "long-range"):
        with HandPipeline.named(name, num_hands=2) as pipe:
            counts[name] = sum(found_at_box(pipe, *f) for f in frames)
    assert counts["long-range"] >= 4, counts
    assert counts["long-range"] > counts["tracking"], counts


def test_a_near_hand_stays_found_in_the_long_range_tracking_window() -> None:
    """A hand at 1 m (the first scene's, about 110 px) held still: once found, the window around it must keep
    finding it. In a window of 3x the hand the palm detector missed it on most frames (found, lost for the grace
    frames, found again by the search)."""
    first = ds.read_scenes(SCENES)[:1]
    (sample,) = range_samples(first, [1.0])
    with HandPipeline.named("long-range", num_hands=1) as pipe:
        found = 0
        for _ in range(30):
            result = pipe.process_jpeg(sample.jpeg)
            found += bool(result.hands) and result.roi_used
    assert found >= 25, f"the tracked hand was found in the window on {found} of 30 frames"


def test_long_range_appearance_follows_a_3_m_hand_and_reads_a_5_m_hand_afresh() -> None:
    """long-range-appearance follows a found hand in its window (VIDEO mode, no palm detection) from 32 px of
    landmarks on: a 3 m hand's landmarks span about 38 px. A 5 m hand (about 23 px) is found afresh in a re-centred
    window every frame: following hands that small, their pixels fused in, read more non-commands as commands."""
    scenes = [s for s in ds.read_scenes(SCENES) if s.label not in ("other", "fist")][::6][:6]
    followed: dict[float, int] = {}
    with HandPipeline.named("long-range-appearance", num_hands=2) as pipe:
        for distance in (3.0, 5.0):
            before = pipe.frames_followed
            for sample in range_samples(scenes, [distance]):
                pipe.reset()
                for _ in range(FRAMES):
                    pipe.process_jpeg(sample.jpeg)
            followed[distance] = pipe.frames_followed - before
    assert followed[3.0] >= len(scenes) and followed[5.0] == 0, followed


def test_long_range_needs_the_pose_model(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="pose landmarker"):
        HandPipeline.composed(person_search=True, pose_task_path=tmp_path / "missing.task")
    with pytest.raises(ValueError, match="near_pose_pause_frames"):
        HandPipeline.composed(person_search=True, near_pose_pause_frames=-1)


def test_unknown_pipeline_name_is_refused() -> None:
    with pytest.raises(ValueError, match="long-range"):
        pipeline_spec("far-far-away")


def test_operator_distance_from_the_hand_size_on_the_range_protocol() -> None:
    from services.vision_worker.ranging import hand_distance_m

    scenes = [b for b in ds.read_scenes(SCENES) if b.label in ("open_palm", "victory", "fist")][::3][:12]
    errors = []
    with HandPipeline.named("tracking") as pipe:
        for smp in range_samples(scenes, [2.0, 4.0]):
            pipe.reset()
            for _ in range(6):
                result = pipe.process_jpeg(smp.jpeg)
            if result.hands:
                estimate = hand_distance_m(result.hands[0], 1280, 82.6)
                assert estimate is not None
                errors.append(estimate / smp.distance_m - 1.0)
    assert len(errors) >= 10, errors
    errors.sort()
    assert abs(errors[len(errors) // 2]) < 0.15, errors  # the median estimate within 15 %
    assert sum(abs(e) < 0.35 for e in errors) >= 0.8 * len(errors), errors


def pose_passes_after_a_near_hand(pause: int, blank_frames: int = 24) -> list[int]:
    """The blank frames (0-based) on which the long-range pipeline made a pose pass after a 1 m hand left."""
    import cv2
    import numpy as np

    (sample,) = range_samples(ds.read_scenes(SCENES)[:1], [1.0])
    ok, blank = cv2.imencode(".jpg", np.zeros((720, 1280, 3), dtype=np.uint8))
    assert ok
    with HandPipeline.named("long-range", num_hands=1, near_pose_pause_frames=pause) as pipe:
        for _ in range(8):
            near = pipe.process_jpeg(sample.jpeg)
        assert near.hands and near.hands[0].box_px[3] >= 48
        assert pipe._person is not None
        pose = pipe._person.pose
        locate = pose.locate
        calls = 0

        def counted(*args, **kwargs):
            nonlocal calls
            calls += 1
            return locate(*args, **kwargs)

        pose.locate = counted
        frames = []
        for frame in range(blank_frames):
            before = calls
            pipe.process_jpeg(blank.tobytes())
            if calls > before:
                frames.append(frame)
    return frames


def test_after_a_near_hand_is_lost_the_search_pauses_its_pose_passes() -> None:
    """A 1 m hand held, then gone: the next near_pose_pause_frames frames of search make no pose pass (a near
    operator is found by the hand passes; a pose pass costs a frame's budget on its own), later ones do."""
    grace = PIPELINES["long-range"].track_grace_frames
    unpaused, paused = pose_passes_after_a_near_hand(0), pose_passes_after_a_near_hand(12)
    assert any(f < 12 for f in unpaused), unpaused
    assert paused and min(paused) >= 12 + grace, paused



def test_the_hand_window_at_a_wrist_alternates_its_view() -> None:
    """Person-first search reads the window at a raised wrist as taken, then mirrored, in turn
    (finding.PERSON_HAND_VIEWS): the palm detector is not mirror-symmetric, so the mirror image is another look."""
    from services.vision_worker.finding import PERSON_HAND_VIEWS

    looks: list[list[bool]] = []  # per stream, the view of each wrist window read
    with HandPipeline.named("long-range", num_hands=1) as pipe:  # one wrist window a frame
        person = pipe._person
        assert person is not None
        detect, follow = pipe.detector.detect, person.find
        in_person_window = False

        def recorded(rgb, window, mirrored):
            if in_person_window:
                looks[-1].append(bool(mirrored))
            return detect(rgb, window, mirrored)

        def following(rgb, mirrored):
            nonlocal in_person_window
            in_person_window = True
            try:
                return follow(rgb, mirrored)
            finally:
                in_person_window = False

        pipe.detector.detect, person.find = recorded, following
        for sample in range_samples(ds.read_scenes(SCENES)[::7][:8], [10.0]):  # hands too small to be found
            pipe.reset()
            looks.append([])
            for _ in range(FRAMES):
                pipe.process_jpeg(sample.jpeg)
    cycle = list(PERSON_HAND_VIEWS)
    assert max(map(len, looks)) > len(cycle), looks  # the cycle came round again
    for stream in looks:  # in turn, from the first window after a reset
        assert stream == (cycle * len(stream))[: len(stream)], looks
    assert any(True in stream and False in stream for stream in looks), looks


def test_a_hand_found_in_the_mirror_image_is_placed_where_it_is_in_the_frame() -> None:
    import cv2
    import numpy as np

    from services.vision_worker import roi

    (sample,) = range_samples(ds.read_scenes(SCENES)[:1], [2.0])
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(sample.jpeg, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    box_h = sample.box_px[3]
    side = round(4 * box_h)
    window = roi.Window(round(sample.centre[0] - side / 2), round(sample.centre[1] - side / 2), side, side)
    with HandPipeline.named("long-range", num_hands=1) as pipe:
        (as_taken,) = pipe.detector.detect(roi.crop_padded(rgb, window), window, mirrored=False)
        (mirror,) = pipe.detector.detect(roi.crop_padded(rgb, window), window, mirrored=True)
    assert mirror.mirrored and not as_taken.mirrored
    gap = np.hypot(*(mirror.points_px[:, :2] - as_taken.points_px[:, :2]).T)
    assert float(np.median(gap)) < 0.15 * box_h, gap  # the same points, not their mirror images
    assert math.dist(mirror.points_px[:, :2].mean(axis=0), sample.centre) < box_h
