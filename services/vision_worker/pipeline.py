"""Frame → gesture: MediaPipe hand landmarks (with ROI tracking), kz42 features, the ONNX gesture classifier."""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from mediapipe import Image, ImageFormat
from mediapipe.tasks.python.core.base_options import BaseOptions
from mediapipe.tasks.python.vision import HandLandmarker, HandLandmarkerOptions, RunningMode

from services.vision_worker import fusion, roi
from services.vision_worker.classifier import GestureClassifier, best_labels
from services.vision_worker.features import N_LANDMARKS, hand_batch, palm_faces_camera
from services.vision_worker.native_log import quiet_notices
from services.vision_worker.views import ViewPooler, ViewReading
from services.vision_worker.window_landmarks import WindowLandmarkers
from shared.vocabulary import FRONT_ONLY, NO_HAND, OTHER

TASK_FILE = "hand_landmarker.task"
# Person-first search reads the hand window at a raised wrist as taken and mirrored in turn (False: as taken).
# The palm detector is not mirror-symmetric, so the mirror image is a second look: in a window of 6x a 5 m hand of
# the range protocol, centred on it, the detector finds 77 % of the hands as taken and 82 % in either view
# (docs/numbers.md, "Long range").
PERSON_HAND_VIEWS: tuple[bool, ...] = (False, True)

class FrameDecodeError(ValueError):
    """The bytes handed to process_jpeg are not a decodable image."""


@dataclass(frozen=True, slots=True)
class HandResult:
    """One hand: landmarks normalised to the full frame (x/W, y/H, z/W), as MediaPipe reports them."""

    landmarks: list[tuple[float, float, float]]
    handedness: str
    handedness_score: float
    box_px: tuple[float, float, float, float]  # x, y, w, h in full-frame pixels
    gesture: str
    score: float


@dataclass(frozen=True, slots=True)
class Recognition:
    """The result for one frame. `gesture` is "none" when no hand was found; then `score` is 0."""

    gesture: str
    score: float
    hands: list[HandResult] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)  # exactly "decode", "landmarks", "classify"
    roi_used: bool = False


@dataclass(frozen=True, slots=True)
class _Found:
    points_px: np.ndarray  # (21, 3) full-frame pixels (z scaled like x)
    handedness: str
    handedness_score: float
    has_depth: bool = True  # False: z is a placeholder (landmarks given without depth), not MediaPipe's estimate
    mirrored: bool = False  # found on the mirror image of the frame (points mapped back to the frame as taken)


# The landmarks' bounding box runs through the finger tips' centres and the knuckles; a photo's hand box (what the
# appearance classifier was trained on) is drawn around the whole hand. Median ratio of the two on training photos,
# width and height (`bench/landmark_box.py`): the width grows more, as the thumb's and little finger's sides are
# left out most. With 1.2 on both, a call whose little finger the landmarks fold in lost that finger's pixels too.
LANDMARK_BOX_GROWTH = (1.36, 1.21)


_MIRRORED_HAND = {"Left": "Right", "Right": "Left"}


def _grown(box: roi.Box, factor: float | tuple[float, float]) -> tuple[float, float, float, float]:
    fx, fy = factor if isinstance(factor, tuple) else (factor, factor)
    w, h = box.w * fx, box.h * fy
    return (box.cx - w / 2.0, box.cy - h / 2.0, w, h)


def _ms(t0: float, t1: float) -> float:
    return (t1 - t0) * 1000.0


class HandPipeline:
    """Runs the hand landmarker and the gesture classifier on frames of one camera.

    Keeps state between frames (the ROI track), so use one instance per video stream and call it in frame order.
    With ROI tracking on, while hands are tracked only the window around them is searched: a new hand elsewhere
    is found once the tracked ones are lost (or after `reset()`).
    """

    def __init__(
        self,
        task_path: str | Path | None = None,
        classifier: GestureClassifier | None = None,
        *,
        num_hands: int = 1,
        min_hand_detection_confidence: float = 0.5,
        min_hand_presence_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
        roi_tracking: bool = True,
        roi_scale: float = roi.DEFAULT_SCALE,
        roi_min_side: int = roi.DEFAULT_MIN_SIDE,
        search_tile_side: int = 256,
        track_grace_frames: int = 2,
        person_search: bool = False,
        pose_task_path: str | Path | None = None,
        pose_tile_side: int = 320,
        person_window_min_side: int = 160,
        hand_window_min_side: int = 64,
        appearance: bool | str | Path = False,
        landmark_weight_at_0px: float = 0.5,
        landmarks_only_px: float = 48.0,
        appearance_floor: float = 0.9,
        visual_tracking: bool = False,
        read_pose_guesses: bool = False,
        appearance_scales: Sequence[float] = (1.0,),
        back_of_hand_rule: bool = True,
        small_hand_floor: float = 0.0,
        appearance_check: float = 0.0,
        two_views: bool = False,
        follow_in_window: bool = True,
        follow_min_px: float = 0.0,
        near_pose_pause_frames: int = 15,
        other_hand_look_frames: int = 10,
    ) -> None:
        if num_hands < 1:
            raise ValueError("num_hands must be at least 1")
        if other_hand_look_frames < 1:
            raise ValueError("other_hand_look_frames must be at least 1")
        if near_pose_pause_frames < 0:
            raise ValueError("near_pose_pause_frames must be 0 or more")
        if task_path is None:
            from shared.config import models_dir

            task_path = Path(models_dir()) / TASK_FILE
        self.task_path = Path(task_path)
        if not self.task_path.is_file():
            raise FileNotFoundError(f"hand landmarker bundle not found: {self.task_path} (run `make models`)")
        self.classifier = classifier if classifier is not None else GestureClassifier()
        self.num_hands = num_hands
        self.roi_tracking = roi_tracking
        self.roi_scale = roi_scale
        self.roi_min_side = roi_min_side
        task = str(self.task_path)

        # Not a method, and no reference to self: the followers keep this factory, and a cycle through the pipeline
        # would leave its landmarkers to the garbage collector, whose close() at an arbitrary moment (in the middle
        # of an import) can deadlock MediaPipe's dispatcher.
        def landmarker(mode: RunningMode, hands: int = num_hands) -> HandLandmarker:
            with quiet_notices():
                return HandLandmarker.create_from_options(HandLandmarkerOptions(
                    base_options=BaseOptions(model_asset_path=task),
                    running_mode=mode,
                    num_hands=hands,
                    min_hand_detection_confidence=min_hand_detection_confidence,
                    min_hand_presence_confidence=min_hand_presence_confidence,
                    min_tracking_confidence=min_tracking_confidence,
                ))

        # IMAGE mode for the search and the person windows: every call is independent, so a tile one frame and
        # the whole frame the next is fine. The tracking window is read in VIDEO mode (window_landmarks.py), which
        # follows the hand from the last frame's landmarks in a window that stays put (roi.WindowAnchor).
        self._landmarker = landmarker(RunningMode.IMAGE)
        self.follow_in_window = follow_in_window and roi_tracking
        self.follow_min_px = follow_min_px  # hands smaller than this are read afresh in a re-centred window
        self._anchor = roi.WindowAnchor(scale=roi_scale, min_side=roi_min_side)
        # One set per view (a follower must see the hand the same way round on every frame it reads) and per number
        # of hands followed. In VIDEO mode MediaPipe runs the palm detector on every frame on which it holds fewer
        # hands than it was made for, so a landmarker made for two that follows one hand costs a full detection
        # every frame (30 ms against 13 ms for one followed hand, docs/numbers.md): one hand tracked is followed by
        # landmarkers made for one, and every `other_hand_look_frames`-th read of the window is a fresh pass that
        # looks for `num_hands`, so a second hand raised into the window is still found.
        self._followers = ({(view, count): WindowLandmarkers(functools.partial(landmarker, RunningMode.VIDEO, count))
                            for view in (False, True) for count in {1, num_hands}}
                           if self.follow_in_window else {})
        self.other_hand_look_frames = other_hand_look_frames
        self._follow_reads = 0
        self._track: list[roi.Box] = []
        self.search_tile_side = search_tile_side
        self.track_grace_frames = track_grace_frames
        self._misses = 0
        self._search: roi.SearchSchedule | None = None
        # Person-first search (long range): a pose pass finds the body, the hand is then searched in an upscaled
        # window around the raised wrist. Only with ROI tracking, since it is a tracker too.
        self.person_search = person_search and roi_tracking
        self.pose_tile_side = pose_tile_side
        self.person_window_min_side = person_window_min_side
        self.hand_window_min_side = hand_window_min_side
        self._pose = None
        if self.person_search:
            from services.vision_worker.person import PoseLocator

            self._pose = PoseLocator(pose_task_path)
        self._person: roi.Box | None = None
        self._person_misses = 0
        self._hand_guesses: list[roi.Box] = []  # from the last pose pass, searched on the next frame
        self._hand_looks = 0  # hand windows read at wrists so far (which of PERSON_HAND_VIEWS comes next)
        # After a near hand (landmarks_only_px or more) is lost, the search skips its pose steps for this many
        # frames: the operator is near, where the hand tiles and the whole frame find the hand, and a pose pass
        # costs 35-75 ms, past the per-frame budget on its own (docs/numbers.md, "Per-frame cost").
        self.near_pose_pause_frames = near_pose_pause_frames
        self._pose_pause = 0
        # Small hands: the appearance classifier on the hand's pixels, fused with the landmark one by hand size
        # (services/vision_worker/fusion.py). True loads models/appearance_classifier.onnx; a path, that file.
        self.appearance = None
        if appearance or appearance_check > 0:
            from services.vision_worker.appearance import AppearanceClassifier

            self.appearance = AppearanceClassifier(None if isinstance(appearance, bool) else appearance)
        # Whether small hands are read with the appearance classifier (fused, visual tracker) or it only checks.
        self.appearance_fusion = bool(appearance)
        # A second opinion on hands the landmarks read alone: a command whose pixels the appearance classifier
        # gives less than this probability is not a command (0: no check). Most misreadings of photos are hands
        # whose landmarks came out wrong (a call's little finger folded in by MediaPipe, read as thumbs up); the
        # pixels still show it.
        self.appearance_check = appearance_check
        # Landmarks found on a small hand keep at least half the say against its pixels. On the range protocol at
        # 5-6 m (23-28 px hands) a weight going to 0 at 16 px read fewer commands right and made 4-6x the false
        # actions: found landmarks, even on a small hand, are better evidence than its 32x32 pixels.
        self.landmark_weight_at_0px = landmark_weight_at_0px
        self.landmarks_only_px = landmarks_only_px
        self.appearance_floor = appearance_floor
        # When the detector loses a small hand: a visual tracker keeps its box for the appearance classifier.
        self._visual = None
        if visual_tracking and self.appearance_fusion:
            from services.vision_worker.visual_track import VisualTracker

            self._visual = VisualTracker()
        self._last_good: tuple[np.ndarray, roi.Box] | None = None  # frame and box of the last small hand found
        self._visual_box: roi.Box | None = None
        self._tracker_turn_next = False
        # Whether the appearance classifier also reads the boxes the pose alone puts at the wrists. Off by default:
        # those boxes are off by a third of a hand or more, and confident misreadings follow.
        self.read_pose_guesses = read_pose_guesses
        self.appearance_scales = tuple(appearance_scales)
        # Victory counts only with the palm towards the camera (features.palm_faces_camera, FRONT_ONLY).
        self.back_of_hand_rule = back_of_hand_rule
        # Hands under landmarks_only_px read as `other` below this score: a hand too small to read surely must
        # give no command rather than a wrong one (on the range protocol most misreadings at 3-4 m score < 0.9).
        self.small_hand_floor = small_hand_floor
        # While a near hand is in view, frames are read alternately as taken and mirrored, each hand's reading
        # pooled with the other view's on the frame before (services/vision_worker/views.py).
        self._views = ViewPooler(min_side=landmarks_only_px) if two_views else None
        self._mirrored_frame = False

    # -- public API -----------------------------------------------------------------------------------------

    def process_jpeg(self, jpeg: bytes) -> Recognition:
        t0 = time.perf_counter()
        buf = np.frombuffer(jpeg, dtype=np.uint8)
        # Straight to RGB (what MediaPipe wants) saves a separate colour conversion of the whole frame.
        rgb = cv2.imdecode(buf, cv2.IMREAD_COLOR_RGB) if buf.size else None
        if rgb is None:
            raise FrameDecodeError(f"could not decode a {len(jpeg)}-byte frame as an image")
        return self._process_rgb(rgb, _ms(t0, time.perf_counter()))

    def process_bgr(self, img: np.ndarray) -> Recognition:
        """An OpenCV BGR uint8 image (h, w, 3); "decode" then times the colour conversion."""
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"expected a BGR uint8 image (h, w, 3), got {img.dtype} {img.shape}")
        t0 = time.perf_counter()
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return self._process_rgb(rgb, _ms(t0, time.perf_counter()))

    def process_landmarks(
        self, points_px: Sequence[Sequence[float]] | np.ndarray | None, image_size: tuple[int, int]
    ) -> Recognition:
        """Classify landmarks given directly (synthetic frames): no decoding, no detection, no ROI.

        `points_px` is 21 (x, y) points in pixels of an unmirrored image of `image_size` (width, height), or
        None/empty for a frame without a hand.
        """
        width, height = int(image_size[0]), int(image_size[1])
        if points_px is None or len(points_px) == 0:
            return self._no_hand({"decode": 0.0, "landmarks": 0.0, "classify": 0.0}, roi_used=False)
        pts = np.asarray(points_px, dtype=np.float64)
        if pts.shape not in ((N_LANDMARKS, 2), (N_LANDMARKS, 3)):
            raise ValueError(f"expected 21 (x, y) points, got shape {pts.shape}")
        has_depth = pts.shape[1] == 3
        if not has_depth:
            pts = np.concatenate([pts, np.zeros((N_LANDMARKS, 1))], axis=1)
        found = [_Found(points_px=pts, handedness="unknown", handedness_score=0.0, has_depth=has_depth)]
        t0 = time.perf_counter()
        hands = self._classify(found, (width, height))
        t1 = time.perf_counter()
        return self._result(hands, {"decode": 0.0, "landmarks": 0.0, "classify": _ms(t0, t1)}, roi_used=False)

    def reset(self) -> None:
        """Forget the tracked hands and person and restart the search (the stream restarts or the camera changes)."""
        self._track, self._misses = [], 0
        self._anchor.reset()
        for followers in self._followers.values():
            followers.forget()
        self._follow_reads = 0
        self._person, self._person_misses = None, 0
        self._hand_guesses = []
        self._hand_looks = 0
        self._pose_pause = 0
        self._search = None
        self._last_good = None
        self._visual_box = None
        if self._visual is not None:
            self._visual.stop()
        if self._views is not None:
            self._views.reset()

    def track_hint(self, boxes_px: Sequence[tuple[float, float, float, float]]) -> None:
        """Search around these boxes (x, y, w, h in pixels) first on the next frame, e.g. from a person detector.

        Has no effect with roi_tracking off.
        """
        self._track = [roi.Box(*map(float, b)) for b in boxes_px] if self.roi_tracking else []

    @property
    def tracked_boxes(self) -> list[tuple[float, float, float, float]]:
        return [b.as_tuple() for b in self._track]

    @property
    def frames_followed(self) -> int:
        """Landmark passes so far that followed a hand in its window with no palm detection (for benchmarks)."""
        return sum(f.followed for f in self._followers.values())

    @property
    def frames_followed_by_hands(self) -> dict[int, int]:
        """frames_followed by the number of hands the following landmarkers were made for."""
        counts: dict[int, int] = {}
        for (_, hands), followers in self._followers.items():
            counts[hands] = counts.get(hands, 0) + followers.followed
        return counts

    def close(self) -> None:
        with quiet_notices():
            self._landmarker.close()
            for followers in self._followers.values():
                followers.close()
            if self._pose is not None:
                self._pose.close()

    def __enter__(self) -> HandPipeline:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ------------------------------------------------------------------------------------------

    def _process_rgb(self, rgb: np.ndarray, decode_ms: float) -> Recognition:
        height, width = rgb.shape[:2]
        t0 = time.perf_counter()
        self._mirrored_frame = self._views.next_view() if self._views is not None else False
        found: list[_Found] = []
        guesses: list[roi.Box] = []  # hands placed by the pose only (no landmarks): read by appearance alone
        roi_used = False
        if self.roi_tracking and self._track:
            # One detector pass per frame: the window around the tracked hand. A miss keeps the window for a
            # few frames (one missed frame rarely means the hand left); then the search takes over.
            # The landmarker follows the hand in a window that stays put while the detector holds it. While the
            # visual tracker holds a lost hand instead, the detector's window is re-centred on the tracker's box
            # every turn and read afresh: following there cost up to twice as much a frame and read fewer 5 m
            # hands right on the range protocol (docs/numbers.md, "Following the hand").
            tracked = roi.union_box(self._track)
            follow = self.follow_in_window and self._visual_box is None and tracked.side >= self.follow_min_px
            if follow:
                window = self._anchor.place(tracked, (width, height))
            else:
                self._anchor.reset()
                window = roi.roi_window(tracked, (width, height), scale=self.roi_scale, min_side=self.roi_min_side)
            # While the visual tracker follows a lost hand, the tracker and the detector (trying to find the hand
            # again) take turns: both on one frame would cost about 35 ms, past the per-frame budget.
            # (a box from the tracker means it is following: it stops itself when it loses the hand)
            tracker_turn = self._visual_box is not None and self._tracker_turn_next
            self._tracker_turn_next = not tracker_turn
            found = [] if tracker_turn else self._detect(window.crop(rgb), window, follow=follow)
            roi_used = bool(found)
            self._misses = 0 if found else self._misses + 1
            if found:
                followed = None
            elif tracker_turn or self._visual_box is None:
                followed = self._follow_visually(rgb)
            else:
                followed = self._visual_box  # the detector's turn missed: the tracker's last box stands
            self._visual_box = followed
            if followed is not None:
                guesses, self._track, self._misses = [followed], [followed], 0
            elif self._misses > self.track_grace_frames:
                self._pose_pause = self.near_pose_pause_frames if tracked.side >= self.landmarks_only_px else 0
                self._track, self._misses = [], 0
                self._anchor.reset()
        elif self._person is not None:
            found, pose_guesses = self._follow_person(rgb)
            guesses = pose_guesses if self.read_pose_guesses else []
            roi_used = bool(found)
        else:
            # Nothing tracked: the whole frame or, on most frames, the next full-resolution tile, so a small hand
            # (or, with person search, a small person) is found within a cycle without raising the per-frame cost.
            pose_allowed = self._pose_pause == 0
            self._pose_pause = max(0, self._pose_pause - 1)
            step = self._search_schedule(width, height).next_step(pose=pose_allowed) if self.roi_tracking else None
            if step is not None and step.kind == "pose":
                assert self._pose is not None
                person = self._pose.locate(rgb, step.window)
                self._person, self._person_misses = (person.box if person else None), 0
            else:
                search = step.window if step is not None else None
                found = self._detect(search.crop(rgb) if search else rgb, search,
                                     mirrored=step.mirrored if step is not None else None)
        if found and self.roi_tracking:
            self._track = [roi.box_from_points(f.points_px[:, :2]) for f in found]
            if self._visual is not None:
                self._visual.stop()
                box = self._track[0]
                small = self._is_small(box)
                # Remember the frame only for a small hand: copying 2.7 MB a frame for a near hand buys nothing.
                self._last_good = (rgb.copy(), box) if small else None
        t1 = time.perf_counter()
        hands = self._classify(found, (width, height), rgb)
        if guesses and not hands and self.appearance_fusion:
            hands = self._classify_by_appearance(guesses, rgb)
        t2 = time.perf_counter()
        timings = {"decode": decode_ms, "landmarks": _ms(t0, t1), "classify": _ms(t1, t2)}
        return self._result(hands, timings, roi_used=roi_used)

    def _follow_visually(self, rgb: np.ndarray) -> roi.Box | None:
        """The lost small hand's box from the visual tracker (started on the last frame it was found in)."""
        if self._visual is None:
            return None
        if not self._visual.active:
            if self._last_good is None:
                return None
            frame, box = self._last_good
            self._last_good = None
            # Starting costs about as much as an update, and this frame already had a detector pass: the box of
            # the last frame the hand was found in stands for this one, the tracker follows from the next.
            self._visual.start(frame, box)
            return box
        return self._visual.update(rgb)

    def _search_schedule(self, width: int, height: int) -> roi.SearchSchedule:
        if self._search is None or self._search.image_size != (width, height):
            self._search = roi.SearchSchedule((width, height), self.search_tile_side,
                                              pose_tile_side=self.pose_tile_side if self.person_search else 0)
        return self._search

    def _follow_person(self, rgb: np.ndarray) -> tuple[list[_Found], list[roi.Box]]:
        """One pass per frame, alternating: pose on a window around the tracked person (which updates where its
        hands should be), then the hand detector in an upscaled window at the raised wrist. A pose pass and a
        hand pass together would cost about 35 ms, past the per-frame budget. Returns the hands found with
        landmarks and the pose's guesses of where hands are (for the appearance classifier)."""
        assert self._pose is not None and self._person is not None
        height, width = rgb.shape[:2]
        if not self._hand_guesses:
            window = roi.upscale_window(self._person, (width, height), scale=1.5,
                                        min_side=self.person_window_min_side)
            person = self._pose.locate(rgb, window)
            if person is None:
                self._person_misses += 1
                if self._person_misses > self.track_grace_frames:
                    self._person, self._person_misses = None, 0
                return [], []
            self._person, self._person_misses = person.box, 0
            self._hand_guesses = person.hand_boxes[: self.num_hands]
            return [], list(self._hand_guesses)
        found: list[_Found] = []
        guesses, self._hand_guesses = self._hand_guesses, []
        mirrored = PERSON_HAND_VIEWS[self._hand_looks % len(PERSON_HAND_VIEWS)]
        self._hand_looks += 1
        for box in guesses:
            hand_window = roi.upscale_window(box, (width, height), scale=6.0, min_side=self.hand_window_min_side)
            found += self._detect(roi.crop_padded(rgb, hand_window), hand_window, mirrored=mirrored)
        return found, guesses

    def _look_due(self) -> bool:
        """Whether this read of the tracking window is a look for more hands: every `other_hand_look_frames`-th
        read while fewer than `num_hands` are tracked. A look is a fresh IMAGE-mode pass (a VIDEO-mode landmarker
        made for `num_hands` would start from where the hands were when it last read, frames ago)."""
        if len(self._track) >= self.num_hands:
            return False
        self._follow_reads += 1
        return self._follow_reads % self.other_hand_look_frames == 0

    def _followers_for(self, mirrored: bool) -> WindowLandmarkers:
        """This view's followers made for as many hands as are tracked (one, or `num_hands`)."""
        return self._followers[(mirrored, 1 if len(self._track) <= 1 else self.num_hands)]

    def _detect(self, rgb: np.ndarray, window: roi.Window | None, *, follow: bool = False,
                mirrored: bool | None = None) -> list[_Found]:
        """Run the landmarker on `rgb` (the whole frame, or the crop `window` of it); points in frame pixels.
        `follow`: `window` is the anchored tracking window, read by this view's VIDEO-mode followers.
        `mirrored`: read the mirror image (None: as this frame's view says)."""
        h, w = rgb.shape[:2]
        mirrored = self._mirrored_frame if mirrored is None else mirrored
        # cv2.flip: a numpy copy of the reversed view costs about 8 ms on a whole 720p frame, cv2.flip 0.2 ms.
        image = Image(image_format=ImageFormat.SRGB, data=cv2.flip(rgb, 1) if mirrored else np.ascontiguousarray(rgb))
        look = follow and self._look_due()
        if follow and not look:
            result = self._followers_for(mirrored).detect(image, self._anchor.generation)
        else:
            result = self._landmarker.detect(image)
            if look and len(result.hand_landmarks) < len(self._track):
                # The look missed a tracked hand (a palm detection loses small hands that following keeps): the
                # followers read this frame as on any other.
                result = self._followers_for(mirrored).detect(image, self._anchor.generation)
        frame_window = window if window is not None else roi.Window(0, 0, w, h)
        out: list[_Found] = []
        for i, marks in enumerate(result.hand_landmarks):
            norm = np.array([(m.x, m.y, m.z) for m in marks], dtype=np.float64)
            if mirrored:
                norm[:, 0] = 1.0 - norm[:, 0]
            pts = roi.crop_to_frame(norm, frame_window)
            cats = result.handedness[i] if i < len(result.handedness) else []
            label = cats[0].category_name if cats else "unknown"
            if mirrored:
                label = _MIRRORED_HAND.get(label, label)
            score = float(cats[0].score) if cats else 0.0
            out.append(_Found(points_px=pts, handedness=label or "unknown", handedness_score=score, mirrored=mirrored))
        return out

    def _classify(self, found: list[_Found], image_size: tuple[int, int],
                  rgb: np.ndarray | None = None) -> list[HandResult]:
        if not found:
            if self._views is not None:
                self._views.pool([])  # the hand must be seen on consecutive frames for its views to pool
            return []
        # The drone camera is not mirrored; the features flip x to the mirrored convention of the training data.
        # kz42 + MediaPipe's depth (features.hand_features): depth tells the palm from the back of the hand. A
        # classifier whose model takes kz42 only uses the first 42 values.
        feats = hand_batch([f.points_px if f.has_depth else f.points_px[:, :2] for f in found], mirrored=False)
        boxes = [roi.box_from_points(f.points_px[:, :2]) for f in found]
        fusion_rgb = rgb if self.appearance_fusion else None  # the image small hands' pixels are read from
        check_rgb = rgb if self.appearance_check > 0 else None  # the image commands are checked against
        checked_by_appearance: list[np.ndarray | None] | None = None  # per hand, where read before the check
        if self._views is None and fusion_rgb is None:
            preds = self.classifier.predict(feats)
        else:
            probs = self.classifier.probabilities(feats)
            if self._views is not None:
                # With two views the check pools too, so every checked hand is read by appearance wherever its
                # reading can pool (not only those the landmarks read as a command): the next frame's other view
                # needs this one's. Elsewhere the check reads the commands alone, as with one view.
                appearance = (self._appearance_for_check(boxes, check_rgb)
                              if check_rgb is not None and self._views.can_pool(boxes) else [None] * len(found))
                pooled = self._views.pool([ViewReading(box, p, f.mirrored, a)
                                           for f, box, p, a in zip(found, boxes, probs, appearance, strict=True)])
                probs = np.stack([r.probabilities for r in pooled])
                checked_by_appearance = [r.appearance for r in pooled]
            preds = best_labels(probs, self.classifier.labels)
            if fusion_rgb is not None:
                preds = self._fuse_small(preds, probs, boxes, fusion_rgb)
        if check_rgb is not None:
            preds = self._check_by_appearance(preds, boxes, check_rgb, checked_by_appearance)
        hands: list[HandResult] = []
        for f, box, (label, score) in zip(found, boxes, preds, strict=True):
            if self.back_of_hand_rule and label in FRONT_ONLY and palm_faces_camera(f.points_px, f.handedness) is False:
                label = OTHER  # a victory sign shown with the back of the hand is not a command
            if score < self.small_hand_floor and self._is_small(box):
                label = OTHER
            norm = roi.frame_px_to_norm(f.points_px, image_size)
            hands.append(
                HandResult(
                    landmarks=[(float(x), float(y), float(z)) for x, y, z in norm],
                    handedness=f.handedness,
                    handedness_score=f.handedness_score,
                    box_px=box.as_tuple(),
                    gesture=label,
                    score=score,
                )
            )
        # The largest hand first: with several in view, the nearest one is most likely the operator's.
        hands.sort(key=lambda h: h.box_px[2] * h.box_px[3], reverse=True)
        return hands

    def _is_small(self, box: roi.Box) -> bool:
        """Under landmarks_only_px: the appearance classifier has a say in its reading, and the small-hand floor."""
        return box.side < self.landmarks_only_px

    def _fuse_small(self, preds: list[tuple[str, float]], p_landmarks: np.ndarray, boxes: list[roi.Box],
                    rgb: np.ndarray) -> list[tuple[str, float]]:
        """Hands under landmarks_only_px: landmark and appearance probabilities pooled by size, then the floor."""
        assert self.appearance is not None
        small = [i for i, b in enumerate(boxes) if self._is_small(b)]
        if not small:
            return preds
        p_app = self._appearance_of(rgb, [boxes[i] for i in small])
        out = list(preds)
        labels = self.classifier.labels
        for row, i in enumerate(small):
            w = fusion.landmark_weight(boxes[i].side, self.landmarks_only_px, self.landmark_weight_at_0px)
            pooled = fusion.fuse(p_landmarks[i], fusion.to_labels(p_app[row], self.appearance.labels, labels), w)
            # The floor is the appearance model's: it applies as far as that model has a say.
            out[i] = fusion.decide(pooled, labels, (1.0 - w) * self.appearance_floor)
        return out

    def _appearance_of(self, rgb: np.ndarray, landmark_boxes: list[roi.Box]) -> np.ndarray:
        """The appearance classifier's probabilities for hands placed by their landmarks."""
        assert self.appearance is not None
        crops = np.stack([self.appearance.crop(rgb, _grown(b, LANDMARK_BOX_GROWTH)) for b in landmark_boxes])
        return self.appearance.probabilities(crops)

    def _is_checked(self, box: roi.Box) -> bool:
        """Whether the appearance check applies to this hand. Where the appearance classifier is fused in, hands under
        landmarks_only_px are left out: its say is in their reading already."""
        return not (self.appearance_fusion and self._is_small(box))

    def _appearance_for_check(self, boxes: list[roi.Box], rgb: np.ndarray) -> list[np.ndarray | None]:
        """The appearance classifier's reading of every hand the check applies to (None for the others)."""
        checked = [i for i, b in enumerate(boxes) if self._is_checked(b)]
        out: list[np.ndarray | None] = [None] * len(boxes)
        if checked:
            for row, p in zip(checked, self._appearance_of(rgb, [boxes[i] for i in checked]), strict=True):
                out[row] = p
        return out

    def _check_by_appearance(self, preds: list[tuple[str, float]], boxes: list[roi.Box], rgb: np.ndarray,
                             known: list[np.ndarray | None] | None = None) -> list[tuple[str, float]]:
        """Commands read from landmarks become `other` where the appearance classifier gives that command less than
        appearance_check. `known` holds readings already made (pooled over two views); the other commands are read
        here."""
        assert self.appearance is not None
        asked = [i for i, (label, _) in enumerate(preds) if label != OTHER and self._is_checked(boxes[i])]
        if not asked:
            return preds
        readings = {i: r for i in asked if known is not None and (r := known[i]) is not None}
        unread = [i for i in asked if i not in readings]
        if unread:
            readings.update(zip(unread, self._appearance_of(rgb, [boxes[i] for i in unread]), strict=True))
        index = {name: k for k, name in enumerate(self.appearance.labels)}
        out = list(preds)
        for i in asked:
            label, score = preds[i]
            k = index.get(label)
            # A command the appearance model has no class for (sideways pointing) is left to the landmarks.
            if k is not None and float(readings[i][k]) < self.appearance_check:
                out[i] = (OTHER, score)
        return out

    def _classify_by_appearance(self, boxes: list[roi.Box], rgb: np.ndarray) -> list[HandResult]:
        """Hands placed without landmarks (by the visual tracker or the pose): the appearance classifier alone,
        floored. Such a box's size is a guess (a tracker is slow to follow a shrinking hand), so the hand is read at
        a few sizes around it and the most confident reading is kept; the floor still decides."""
        assert self.appearance is not None
        scales = self.appearance_scales
        crops = np.stack([self.appearance.crop(rgb, _grown(b, f)) for b in boxes for f in scales])
        probs = self.appearance.probabilities(crops).reshape(len(boxes), len(scales), -1)
        hands = []
        for box, per_scale in zip(boxes, probs, strict=True):
            best = per_scale[int(np.argmax(per_scale.max(axis=1)))]
            label, score = fusion.decide(best, self.appearance.labels, self.appearance_floor)
            hands.append(HandResult(landmarks=[], handedness="unknown", handedness_score=0.0, box_px=box.as_tuple(),
                                    gesture=label, score=score))
        return hands

    @staticmethod
    def _no_hand(timings: dict[str, float], roi_used: bool) -> Recognition:
        return Recognition(gesture=NO_HAND, score=0.0, hands=[], timings_ms=timings, roi_used=roi_used)

    def _result(self, hands: list[HandResult], timings: dict[str, float], roi_used: bool) -> Recognition:
        if not hands:
            return self._no_hand(timings, roi_used)
        return Recognition(
            gesture=hands[0].gesture, score=hands[0].score, hands=hands, timings_ms=timings, roi_used=roi_used
        )
