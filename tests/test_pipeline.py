"""The whole vision pipeline on real shared photos pasted into 1280×720 frames."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from shared.config import REPO_ROOT, data_dir

TASK = REPO_ROOT / "models" / "hand_landmarker.task"
DATA = data_dir()
PALMS = DATA / "photos" / "palm" if DATA else None

if PALMS is None or not PALMS.is_dir():
    pytest.skip("shared data not found (set SKYHAND_DATA): photos/palm/", allow_module_level=True)
if not TASK.is_file():
    pytest.skip("models/hand_landmarker.task missing: run `make models`", allow_module_level=True)

from mediapipe.tasks.python.vision import HandLandmarkerResult  # noqa: E402

from services.vision_worker.pipeline import FrameDecodeError, HandPipeline  # noqa: E402

FRAME_W, FRAME_H = 1280, 720
TIMING_KEYS = {"decode", "landmarks", "classify"}


def largest_palms(n: int) -> list[np.ndarray]:
    """The n largest palm crops (least upscaling needed), in a fixed order."""
    imgs = [(f.name, cv2.imread(str(f))) for f in sorted(PALMS.glob("*.jpg"))]
    imgs = [(name, im) for name, im in imgs if im is not None]
    imgs.sort(key=lambda t: (-t[1].shape[0] * t[1].shape[1], t[0]))
    return [im for _, im in imgs[:n]]


def paste(photo: np.ndarray, hand_px: int, centre: tuple[int, int] = (640, 360),
          onto: np.ndarray | None = None) -> tuple[np.ndarray, tuple]:
    """The crop scaled to hand_px tall, padded with its own edge pixels (a bare tight crop gives the detector no
    wrist or background), on a plain grey frame (or a copy of `onto`). Returns the frame and the crop's box."""
    s = hand_px / photo.shape[0]
    img = cv2.resize(photo, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC if s > 1 else cv2.INTER_AREA)
    h, w = img.shape[:2]
    border = int(0.3 * hand_px)
    padded = cv2.copyMakeBorder(img, border, border, border, border, cv2.BORDER_REPLICATE)
    frame = np.full((FRAME_H, FRAME_W, 3), (118, 122, 126), dtype=np.uint8) if onto is None else onto.copy()
    ph, pw = padded.shape[:2]
    x0, y0 = centre[0] - pw // 2, centre[1] - ph // 2
    frame[y0 : y0 + ph, x0 : x0 + pw] = padded
    return frame, (x0 + border, y0 + border, w, h)


def jpeg(frame: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def whole() -> Iterator[HandPipeline]:
    with HandPipeline.composed(TASK, roi_tracking=False) as p:
        yield p


@pytest.fixture(scope="module")
def tracked() -> Iterator[HandPipeline]:
    with HandPipeline.composed(TASK, roi_tracking=True) as p:
        yield p


def test_palm_photo_at_200px_is_detected_and_classified(whole: HandPipeline) -> None:
    hits = 0
    for photo in largest_palms(8):
        frame, (bx, by, bw, bh) = paste(photo, 200)
        r = whole.process_jpeg(jpeg(frame))
        assert set(r.timings_ms) == TIMING_KEYS and not r.roi_used
        if not r.hands:
            continue
        assert r.gesture == "open_palm", f"a palm read as {r.gesture} ({r.score:.2f})"
        hand = r.hands[0]
        assert r.score == hand.score and 0.5 < r.score <= 1.0
        x, y, w, h = hand.box_px
        # The landmarks lie on the pasted hand, at its size (full-frame pixel coordinates).
        assert bx - 20 <= x and x + w <= bx + bw + 20 and by - 20 <= y and y + h <= by + bh + 20
        assert 120 <= h <= 230
        lm = np.array(hand.landmarks)
        assert lm.shape == (21, 3)
        assert np.all((lm[:, 0] > 0.3) & (lm[:, 0] < 0.7) & (lm[:, 1] > 0.2) & (lm[:, 1] < 0.8))
        assert hand.handedness in {"Left", "Right"}
        hits += 1
    assert hits >= 5, f"only {hits} of the 8 largest palm photos found at 200 px"


def test_roi_tracking_maps_landmarks_back(whole: HandPipeline, tracked: HandPipeline) -> None:
    for photo in largest_palms(8):
        frame = jpeg(paste(photo, 200, centre=(900, 300))[0])
        ref = whole.process_jpeg(frame)
        if ref.hands:
            break
    else:
        pytest.fail("no palm photo found at 200 px")
    tracked.reset()
    first = tracked.process_jpeg(frame)
    second = tracked.process_jpeg(frame)
    assert not first.roi_used and second.roi_used
    assert second.gesture == ref.gesture == "open_palm"
    a = np.array(ref.hands[0].landmarks)[:, :2] * (FRAME_W, FRAME_H)
    b = np.array(second.hands[0].landmarks)[:, :2] * (FRAME_W, FRAME_H)
    assert np.abs(a - b).mean() < 6.0, "ROI landmarks do not land where the whole-frame ones do"
    # The hand leaves: the window is searched again for track_grace_frames frames, then the track is dropped.
    blank = jpeg(np.full((FRAME_H, FRAME_W, 3), 120, np.uint8))
    for _ in range(tracked.spec.track_grace_frames):
        empty = tracked.process_jpeg(blank)
        assert empty.gesture == "none" and not empty.roi_used and tracked.tracked_boxes != []
    tracked.process_jpeg(blank)
    assert tracked.tracked_boxes == []


def test_a_held_hand_is_followed_in_its_window_without_a_palm_detection_and_a_moved_one_found_again(
    whole: HandPipeline,
) -> None:
    """In the tracking window the landmarker follows the hand from frame to frame (VIDEO mode): once each view has
    started on the window, every frame is a following pass, and the reading stays what IMAGE mode gives. A hand
    that jumps across the frame is outside the window: the window moves and the hand is found again."""
    for photo in largest_palms(8):
        frame = jpeg(paste(photo, 200, centre=(900, 300))[0])
        if whole.process_jpeg(frame).gesture == "open_palm":
            break
    else:
        pytest.fail("no palm photo read as open_palm at 200 px")
    with HandPipeline.composed(TASK, roi_tracking=True, two_views=True) as pipe:
        readings = [pipe.process_jpeg(frame) for _ in range(8)]
        assert all(r.gesture == "open_palm" for r in readings[1:]), [r.gesture for r in readings]
        # Frame 1 searches, frames 2 and 3 start one view each on the window, frames 4-8 follow.
        assert pipe.frames_followed == 5
        assert pipe._window is not None
        generation = pipe._window.anchor.generation
        moved = jpeg(paste(photo, 200, centre=(300, 420))[0])
        # The old window misses for the grace frames, the search finds the hand, a new window is placed on it.
        for _ in range(pipe.spec.track_grace_frames + 8):
            last = pipe.process_jpeg(moved)
            if last.roi_used:
                break
        assert last.roi_used and last.gesture == "open_palm"
        assert pipe._window.anchor.generation > generation
        box = last.hands[0].box_px
        assert abs(box[0] + box[2] / 2 - 300) < 60 and abs(box[1] + box[3] / 2 - 420) < 60
    # A hand under follow_min_px is read afresh every frame (a palm detection in a re-centred window).
    with HandPipeline.composed(TASK, roi_tracking=True, two_views=True, follow_min_px=1000.0) as afresh:
        readings = [afresh.process_jpeg(frame) for _ in range(6)]
        assert all(r.gesture == "open_palm" for r in readings[1:]) and afresh.frames_followed == 0


class _BlindLandmarker:
    """An IMAGE-mode landmarker that finds no hand, counting its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def detect(self, image: object) -> HandLandmarkerResult:
        self.calls += 1
        return HandLandmarkerResult(handedness=[], hand_landmarks=[], hand_world_landmarks=[])


def test_one_tracked_hand_is_followed_for_one_hand_and_a_second_hand_raised_into_the_window_is_found(
    whole: HandPipeline,
) -> None:
    """With num_hands=2, one tracked hand is followed by landmarkers made for one (a landmarker made for two runs
    the palm detector on every frame it holds only one), and every other_hand_look_frames-th read is a fresh pass
    that looks for two, so a second hand raised next to the first is found within that many frames and then
    followed with it."""
    palms = [p for p in largest_palms(8) if whole.process_jpeg(jpeg(paste(p, 150)[0])).gesture == "open_palm"]
    assert len(palms) >= 2, "fewer than two palm photos read as open_palm at 150 px"
    one, _ = paste(palms[0], 150, centre=(560, 360))
    two, _ = paste(palms[1], 150, centre=(760, 360), onto=one)
    with HandPipeline.composed(TASK, roi_tracking=True, roi_scale=4.0, num_hands=2,
                               other_hand_look_frames=5) as pipe:
        readings = [pipe.process_jpeg(jpeg(one)) for _ in range(8)]
        assert all(len(r.hands) == 1 and r.gesture == "open_palm" for r in readings[1:])
        # Frame 1 searches, frame 2 starts a one-hand follower, the 5th read looks for two (and finds one).
        assert pipe.frames_followed_by_hands[1] >= 5 and pipe.frames_followed_by_hands[2] == 0
        counts = [len(pipe.process_jpeg(jpeg(two)).hands) for _ in range(6)]
        assert 2 in counts[:5], counts
        assert counts[-1] == 2, counts
        assert pipe.frames_followed_by_hands[2] >= 1
    # Without the look, the one-hand followers keep the first hand alone.
    with HandPipeline.composed(TASK, roi_tracking=True, roi_scale=4.0, num_hands=2,
                               other_hand_look_frames=1000) as pipe:
        for _ in range(8):
            pipe.process_jpeg(jpeg(one))
        assert [len(pipe.process_jpeg(jpeg(two)).hands) for _ in range(6)] == [1] * 6
    # A look that misses the tracked hand (as a palm detection misses small hands that following keeps) leaves
    # the frame to the followers: the hand is reported on every frame.
    with HandPipeline.composed(TASK, roi_tracking=True, roi_scale=4.0, num_hands=2,
                               other_hand_look_frames=3) as pipe:
        pipe.process_jpeg(jpeg(one))
        real, blind = pipe.detector.landmarker, _BlindLandmarker()
        pipe.detector.landmarker = blind  # type: ignore[assignment]
        try:
            assert [len(pipe.process_jpeg(jpeg(one)).hands) for _ in range(7)] == [1] * 7
            assert blind.calls == 2  # reads 3 and 6 were looks
        finally:
            pipe.detector.landmarker = real
    with pytest.raises(ValueError, match="other_hand_look_frames"):
        HandPipeline.composed(TASK, other_hand_look_frames=0)


def test_roi_finds_a_small_hand_the_whole_frame_misses(whole: HandPipeline, tracked: HandPipeline) -> None:
    """At 60 px MediaPipe's whole-frame detector (a 192 px downscale) misses the hand; a window around where
    the hand is expected finds it."""
    whole_hits = roi_hits = 0
    for photo in largest_palms(5):
        frame, box = paste(photo, 60)
        data = jpeg(frame)
        whole_hits += bool(whole.process_jpeg(data).hands)
        tracked.reset()
        tracked.track_hint([box])
        r = tracked.process_jpeg(data)
        roi_hits += r.roi_used and r.gesture == "open_palm"
    assert roi_hits >= 4 and roi_hits > whole_hits, (roi_hits, whole_hits)


def test_no_hand_frame(whole: HandPipeline) -> None:
    r = whole.process_bgr(np.full((FRAME_H, FRAME_W, 3), 200, np.uint8))
    assert r.gesture == "none" and r.score == 0.0 and r.hands == []
    assert set(r.timings_ms) == TIMING_KEYS and all(v >= 0 for v in r.timings_ms.values())


def test_bad_jpeg_is_refused(whole: HandPipeline) -> None:
    with pytest.raises(FrameDecodeError):
        whole.process_jpeg(b"\xff\xd8 definitely not a jpeg")
    with pytest.raises(FrameDecodeError):
        whole.process_jpeg(b"")


def test_process_landmarks_classifies_synthetic_hands(whole: HandPipeline) -> None:
    # A CSV row (g11 "Move Left": pointing to the user's own left in the mirrored training view) drawn as the
    # unmirrored drone camera sees it: x flipped, so the finger points to the image's right.
    row = (
        "0.0000,0.0000,-0.1186,-0.2213,-0.3043,-0.2885,-0.4545,-0.2806,-0.5494,-0.2213,-0.4545,-0.3241,-0.7233,"
        "-0.3399,-0.8775,-0.3399,-1.0000,-0.3399,-0.4941,-0.1937,-0.6245,-0.1937,-0.5534,-0.1897,-0.4664,-0.1897,"
        "-0.4862,-0.0672,-0.5613,-0.0909,-0.4980,-0.0909,-0.4308,-0.0830,-0.4585,0.0514,-0.4941,0.0079,-0.4348,"
        "0.0040,-0.3715,0.0079"
    )
    rel = np.array([float(v) for v in row.split(",")]).reshape(21, 2)
    pts = np.column_stack([640 - rel[:, 0] * 120, 400 + rel[:, 1] * 120])
    r = whole.process_landmarks([tuple(p) for p in pts], (FRAME_W, FRAME_H))
    assert r.gesture == "point_left_user", (r.gesture, r.score)
    assert r.timings_ms["decode"] == 0.0 and r.timings_ms["landmarks"] == 0.0 and set(r.timings_ms) == TIMING_KEYS
    x, y, w, h = r.hands[0].box_px
    assert (x, y) == pytest.approx((pts[:, 0].min(), pts[:, 1].min()))
    assert (w, h) == pytest.approx((np.ptp(pts[:, 0]), np.ptp(pts[:, 1])))
    assert r.hands[0].landmarks[0][:2] == pytest.approx((640 / FRAME_W, 400 / FRAME_H))
    # The same picture flipped (finger to the image's left) is the user pointing to their own right.
    mirrored = np.column_stack([640 + rel[:, 0] * 120, 400 + rel[:, 1] * 120])
    assert whole.process_landmarks(mirrored, (FRAME_W, FRAME_H)).gesture == "point_right_user"
    assert whole.process_landmarks([], (FRAME_W, FRAME_H)).gesture == "none"
    assert whole.process_landmarks(None, (FRAME_W, FRAME_H)).gesture == "none"
    with pytest.raises(ValueError):
        whole.process_landmarks([(1.0, 2.0)] * 5, (FRAME_W, FRAME_H))


def test_missing_bundle_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="make models"):
        HandPipeline.composed(tmp_path / "nope.task")


def test_victory_counts_only_with_the_palm_towards_the_camera(whole: HandPipeline) -> None:
    from offline import dataset as ds

    wide = DATA / "photos_wide"
    if not (wide / "peace_inverted").is_dir():
        pytest.skip("photos_wide/ not in the shared data")

    def readings(pipe: HandPipeline, cls: str) -> list[str]:
        out = []
        for f in sorted((wide / cls).glob("*.jpg")):
            img = cv2.imread(str(f))
            r = pipe.process_bgr(ds.prepare_crop(img, *ds.PREP_CASCADE[0]))
            out.append(r.gesture)
        return out

    inverted, upright = readings(whole, "peace_inverted"), readings(whole, "peace")
    assert len(inverted) >= 8 and len(upright) >= 8
    assert inverted.count("victory") <= 1, inverted  # the back of the hand: not a command
    assert upright.count("victory") >= 0.8 * len(upright), upright
    with HandPipeline.composed(TASK, roi_tracking=False, back_of_hand_rule=False) as without_rule:
        # what the rule is there for
        assert readings(without_rule, "peace_inverted").count("victory") >= len(inverted) // 2


def test_palm_facing_is_the_same_in_a_mirrored_image() -> None:
    from services.vision_worker.features import palm_faces_camera

    # wrist at the bottom, index knuckle to the left of the little-finger knuckle
    pts = np.zeros((21, 2))
    pts[0], pts[5], pts[17] = (100, 200), (80, 120), (130, 125)
    facing = palm_faces_camera(pts, "Right")
    assert facing is not None
    assert palm_faces_camera(pts, "Left") is (not facing)
    mirrored = pts.copy()
    mirrored[:, 0] = 640 - mirrored[:, 0]
    assert palm_faces_camera(mirrored, "Left") is facing  # mirroring flips handedness and the turn together
    assert palm_faces_camera(pts, "unknown") is None


def test_a_small_hand_needs_the_small_hand_floor_to_command() -> None:
    class Unsure:
        """A classifier that reads every hand as victory at 0.8."""

        labels = ("victory", "other")
        model_hash = "test"

        def predict(self, feats: np.ndarray) -> list[tuple[str, float]]:
            return [("victory", 0.8)] * len(feats)

    template = np.array([(np.cos(a), np.sin(a)) for a in np.linspace(0, 2 * np.pi, 21)])

    def read(pipe: HandPipeline, side_px: float) -> str:
        pts = 640 + template * side_px / 2.0
        return pipe.process_landmarks([tuple(p) for p in pts], (FRAME_W, FRAME_H)).gesture

    unsure: Any = Unsure()  # a stand-in for a GestureClassifier
    # The points are a circle, no hand's shape: the shape rule is off so that the floor is tested alone.
    with HandPipeline.composed(TASK, unsure, roi_tracking=False, small_hand_floor=0.9, shape_rule=False) as pipe:
        assert read(pipe, 120) == "victory"  # large: the floor does not apply
        assert read(pipe, 30) == "other"  # under 48 px and under 0.9: no command
    with HandPipeline.composed(TASK, unsure, roi_tracking=False, small_hand_floor=0.0, shape_rule=False) as pipe:
        assert read(pipe, 30) == "victory"


def test_the_appearance_check_turns_a_command_its_pixels_contradict_into_other() -> None:
    from services.vision_worker.appearance import APPEARANCE_LABELS

    class SeesAFist:
        """An appearance classifier sure that every hand is a fist."""

        labels = APPEARANCE_LABELS

        def __init__(self, real: object) -> None:
            self.crop = real.crop  # type: ignore[attr-defined]

        def probabilities(self, crops: np.ndarray) -> np.ndarray:
            out = np.zeros((len(crops), len(self.labels)), dtype=np.float32)
            out[:, self.labels.index("fist")] = 1.0
            return out

    frames = [jpeg(paste(photo, 200)[0]) for photo in largest_palms(6)]
    with HandPipeline.composed(TASK, roi_tracking=False, appearance_check=0.05) as pipe:
        assert pipe.appearance is not None and not pipe.spec.fuses_appearance
        agreed = [pipe.process_jpeg(f).gesture for f in frames]
        # The real appearance model agrees with the landmarks on clear palms: the check keeps them.
        assert agreed.count("open_palm") >= 4, agreed
        pipe.appearance = SeesAFist(pipe.appearance)  # type: ignore[assignment]
        vetoed = [pipe.process_jpeg(f).gesture for f in frames]
    assert all(g in ("other", "none") for g in vetoed), vetoed
    assert vetoed.count("other") == agreed.count("open_palm")
    with HandPipeline.composed(TASK, roi_tracking=False) as unchecked:
        assert unchecked.appearance is None  # no check, no appearance model loaded


def test_the_appearance_check_reads_the_landmark_box_grown_to_a_photo_box() -> None:
    """The landmark box runs through the finger tips' centres; the appearance model learnt whole-hand photo boxes,
    which are wider still than they are taller (the thumb's and little finger's sides): the check must crop that."""
    from services.vision_worker.reading import LANDMARK_BOX_GROWTH

    seen: list[tuple[float, float, float, float]] = []

    class Recording:
        def __init__(self, real: object) -> None:
            self.labels = real.labels  # type: ignore[attr-defined]
            self._real = real

        def crop(self, rgb: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
            seen.append(box)
            return self._real.crop(rgb, box)  # type: ignore[attr-defined]

        def probabilities(self, crops: np.ndarray) -> np.ndarray:
            return self._real.probabilities(crops)  # type: ignore[attr-defined]

    frames = [jpeg(paste(photo, 200)[0]) for photo in largest_palms(3)]
    with HandPipeline.composed(TASK, roi_tracking=False, appearance_check=0.05) as pipe:
        pipe.appearance = Recording(pipe.appearance)  # type: ignore[assignment]
        results = [pipe.process_jpeg(f) for f in frames]
    hands = [r.hands[0] for r in results if r.hands and r.hands[0].gesture != "other"]
    assert hands and len(seen) == len(hands)
    fx, fy = LANDMARK_BOX_GROWTH
    assert fx > fy > 1.0
    for hand, (x, y, w, h) in zip(hands, seen, strict=True):
        hx, hy, hw, hh = hand.box_px
        assert w == pytest.approx(hw * fx) and h == pytest.approx(hh * fy)
        assert x + w / 2 == pytest.approx(hx + hw / 2) and y + h / 2 == pytest.approx(hy + hh / 2)


def test_the_mirror_view_reports_the_hand_where_it_is_in_the_frame_as_taken() -> None:
    frame, (x, _, w, _) = paste(largest_palms(1)[0], 200, centre=(420, 360))
    with HandPipeline.composed(TASK, roi_tracking=False, two_views=True) as two:
        upright = two.process_bgr(frame)
        mirrored = two.process_bgr(frame)  # a near hand was found as taken: the next frame is read mirrored
    assert mirrored.hands and upright.hands
    a, b = mirrored.hands[0], upright.hands[0]
    side = max(b.box_px[2], b.box_px[3])
    assert abs((a.box_px[0] + a.box_px[2] / 2) - (b.box_px[0] + b.box_px[2] / 2)) < 0.1 * side
    assert abs((a.box_px[1] + a.box_px[3] / 2) - (b.box_px[1] + b.box_px[3] / 2)) < 0.1 * side
    assert x - 0.2 * w < b.box_px[0] + b.box_px[2] / 2 < x + 1.2 * w
    thumb_tip = 4
    assert abs(a.landmarks[thumb_tip][0] - b.landmarks[thumb_tip][0]) * FRAME_W < 0.1 * side  # not the mirror image
    assert a.handedness == b.handedness
    assert a.gesture == b.gesture == "open_palm"


def test_with_two_views_the_appearance_check_pools_both_views_readings() -> None:
    from services.vision_worker.appearance import APPEARANCE_LABELS

    class SeesPalmThenFist:
        """An appearance classifier whose readings alternate: sure of a palm, then sure of a fist, ..."""

        labels = APPEARANCE_LABELS

        def __init__(self, real: object) -> None:
            self.crop = real.crop  # type: ignore[attr-defined]
            self.calls = 0

        def probabilities(self, crops: np.ndarray) -> np.ndarray:
            out = np.zeros((len(crops), len(self.labels)), dtype=np.float32)
            out[:, self.labels.index("open_palm" if self.calls % 2 == 0 else "fist")] = 1.0
            self.calls += 1
            return out

    frame = paste(largest_palms(1)[0], 200)[0]

    def read(two_views: bool) -> tuple[list[str], int]:
        with HandPipeline.composed(TASK, roi_tracking=False, appearance_check=0.3, two_views=two_views) as pipe:
            fake = SeesPalmThenFist(pipe.appearance)
            pipe.appearance = fake  # type: ignore[assignment]
            return [pipe.process_bgr(frame).gesture for _ in range(4)], fake.calls

    one_view, calls = read(False)
    assert one_view == ["open_palm", "other", "open_palm", "other"] and calls == 4
    # Two views: from the second frame on, each frame's reading (1.0 or 0.0 palm) is averaged with the other view's
    # on the frame before, 0.5: above the check, so the palm stands.
    two, calls = read(True)
    assert two == ["open_palm"] * 4 and calls == 4
