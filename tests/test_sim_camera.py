"""The simulated camera: range-true hand size, placement at the projection, imagery modes, pacing."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.drone_agent.sim.camera import CameraModel, SimCamera, SimCameraConfig
from services.drone_agent.sim.imagery import (
    PHOTO_CLASSES,
    Display,
    LandmarkTemplates,
    PhotoLibrary,
    default_data_dir,
    photos_available,
)
from services.drone_agent.sim.operator import OperatorConfig, ScenarioOperator
from services.drone_agent.sim.physics import yaw_facing_operator
from services.drone_agent.sim.scenario import parse_scenario
from services.drone_agent.sim.world import SimWorld
from services.drone_agent.vehicle import Camera, FlightState, VehicleState

F = 640.0 / math.tan(math.radians(41.3))
HAND = (0.15, -0.25, 1.5)
EXACT = SimCameraConfig(jitter_px=0.0, jitter_scale=0.0, feather_frac=0.0, context_pad_frac=0.0)
MAGENTA = (255, 0, 255)


def state_at(x: float, y: float, z: float, yaw: float | None = None) -> VehicleState:
    return VehicleState(
        flight_state=FlightState.FLYING if z > 0 else FlightState.LANDED, position_m=(x, y, z),
        velocity_mps=(0.0, 0.0, 0.0), yaw_rad=yaw_facing_operator((x, y, z)) if yaw is None else yaw,
        battery_pct=90.0, home_m=(x, y, 0.0), time_s=0.0,
    )


def expected_pixel(state: VehicleState, point: tuple[float, float, float],
                   mount: float = 0.05) -> tuple[float, float]:
    """Pinhole projection written out independently of the camera module."""
    cx, cy, cz = state.position_m[0], state.position_m[1], state.position_m[2] + mount
    dx, dy, dz = point[0] - cx, point[1] - cy, point[2] - cz
    yaw = state.yaw_rad
    depth = dx * math.cos(yaw) + dy * math.sin(yaw)
    right = dx * math.sin(yaw) - dy * math.cos(yaw)
    return 640.0 + F * right / depth, 360.0 - F * dz / depth


def fake_photos(root: Path, colour: tuple[int, int, int] | None = None, per_class: int = 2) -> Path:
    """A data folder of synthetic 90×60 'photos': red top half (the finger tips) over a blue bottom half,
    or one solid colour, so a test can find them in a frame."""
    for cls in {c for cs in PHOTO_CLASSES.values() for c in cs}:
        (root / "photos" / cls).mkdir(parents=True, exist_ok=True)
        for i in range(per_class):
            img = np.zeros((90, 60, 3), np.uint8)
            if colour is None:
                img[:45] = (0, 0, 255)
                img[45:] = (255, 0, 0)
                img[:, :, 1] = 10 * i  # photos of a class differ, so a re-show is visible
            else:
                img[:] = colour
            # PNG bytes under a .jpg name: the library globs *.jpg, cv2 reads by content, colours stay exact.
            cv2.imwrite(str(root / "photos" / cls / f"{i}.png"), img)
            (root / "photos" / cls / f"{i}.png").rename(root / "photos" / cls / f"{i}.jpg")
    return root


def colour_mask(frame: np.ndarray, bgr: tuple[int, int, int], tol: int = 60) -> np.ndarray:
    return np.all(np.abs(frame.astype(int) - np.array(bgr)) < tol, axis=2)


def bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(mask)
    assert len(xs) > 0, "colour not found in the frame"
    return int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)


def test_camera_model_is_the_tello_one() -> None:
    cam = CameraModel()
    assert cam.focal_px == pytest.approx(728.5, abs=0.1)
    assert (cam.width, cam.height) == (1280, 720)


@pytest.mark.parametrize(("gesture", "length_m"), [("open_palm", 0.19), ("fist", 0.10), ("victory", 0.19)])
@pytest.mark.parametrize("distance", [1.5, 2.5, 3.5])
def test_hand_pixel_height_is_f_l_over_d(tmp_path: Path, gesture: str, length_m: float,
                                         distance: float) -> None:
    data = fake_photos(tmp_path, colour=MAGENTA)
    state = state_at(distance, 0.0, 1.0)
    cam = SimCamera(lambda: state, photos=PhotoLibrary(data), config=EXACT)
    cam.set_display(Display(gesture=gesture, show_id=1, hand_m=HAND))
    frame = cam.render().bgr
    d = math.dist(HAND, (distance, 0.0, 1.05))
    _, _, w, h = bbox(colour_mask(frame, MAGENTA))
    assert h == pytest.approx(F * length_m / d, rel=0.03)
    assert w == pytest.approx(h * 60 / 90, rel=0.06)  # aspect kept


def test_hand_is_placed_at_the_projection(tmp_path: Path) -> None:
    data = fake_photos(tmp_path, colour=MAGENTA)
    for state in (state_at(2.0, 0.0, 1.0), state_at(1.8, 1.2, 1.4), state_at(2.5, -0.8, 0.8)):
        cam = SimCamera(lambda s=state: s, photos=PhotoLibrary(data), config=EXACT)
        cam.set_display(Display(gesture="open_palm", show_id=1, hand_m=HAND))
        x, y, w, h = bbox(colour_mask(cam.render().bgr, MAGENTA))
        u, v = expected_pixel(state, HAND)
        assert (x + (w - 1) / 2, y + (h - 1) / 2) == pytest.approx((u, v), abs=1.5)
    # Seen from in front, the operator's right hand (-y) is on image left: the camera is not mirrored.
    assert expected_pixel(state_at(2.0, 0.0, 1.0), HAND)[0] < 640


def test_jitter_is_small_and_the_photo_is_held_for_a_showing(tmp_path: Path) -> None:
    data = fake_photos(tmp_path)
    state = state_at(2.0, 0.0, 1.0)
    cam = SimCamera(lambda: state, photos=PhotoLibrary(data, seed=1), seed=1)
    cam.set_display(Display(gesture="victory", show_id=1, hand_m=HAND))
    u, v = expected_pixel(state, HAND)
    expected = F * 0.19 / math.dist(HAND, (2.0, 0.0, 1.05))
    photos, centres, lengths = set(), [], []
    for _ in range(40):
        cam.set_display(Display(gesture="victory", show_id=1, hand_m=HAND))  # as every world tick does
        cam.render()
        t = cam.last_truth
        assert t is not None and t.in_frame
        photos.add(t.photo)
        centres.append(t.center_px)
        lengths.append(t.box_px[3])
    assert len(photos) == 1  # the same pose for the whole showing
    offsets = np.abs(np.array(centres) - (u, v))
    assert offsets.max() <= 2.0 + 1e-9 and offsets.max() > 0.5  # jitter exists and is bounded
    assert max(abs(h / expected - 1) for h in lengths) <= 0.03 + 1.0 / expected

    cam.reshow()
    cam.render()
    assert cam.last_truth is not None and cam.last_truth.photo not in photos


def test_pointing_photos_are_turned_so_left_points_to_image_right(tmp_path: Path) -> None:
    data = fake_photos(tmp_path)  # red = finger tips, at the top of the upright photo
    state = state_at(2.0, 0.0, 1.0)
    centres = {}
    for gesture in ("point_left_user", "point_right_user", "pointing_up"):
        cam = SimCamera(lambda: state, photos=PhotoLibrary(data), config=EXACT)
        cam.set_display(Display(gesture=gesture, show_id=1, hand_m=HAND))
        frame = cam.render().bgr
        red, blue = colour_mask(frame, (0, 0, 255)), colour_mask(frame, (255, 0, 0))
        centres[gesture] = (np.argwhere(red).mean(axis=0), np.argwhere(blue).mean(axis=0))  # (row, col)
        if gesture != "pointing_up":
            # Turned by 90°: the hand's 0.19 m now lies across the image.
            _, _, w, _ = bbox(red | blue)
            assert w == pytest.approx(F * 0.19 / math.dist(HAND, (2.0, 0.0, 1.05)), rel=0.04)
    (r_red, c_red), (r_blue, c_blue) = centres["point_left_user"]
    assert c_red > c_blue + 10 and abs(r_red - r_blue) < 3  # operator's left = image right
    (r_red, c_red), (r_blue, c_blue) = centres["point_right_user"]
    assert c_red < c_blue - 10 and abs(r_red - r_blue) < 3
    (r_red, c_red), (r_blue, c_blue) = centres["pointing_up"]
    assert r_red < r_blue - 10


def test_template_mode_gives_21_points_when_there_is_no_data(tmp_path: Path) -> None:
    world = SimWorld.from_scenario("short-hop", data_dir=tmp_path / "nothing-here", seed=2)
    assert world.imagery == "landmark-templates"
    assert isinstance(world.camera, Camera)
    state = state_at(1.8, 0.0, 1.0)
    world.camera.set_display(Display(gesture="open_palm", show_id=1, hand_m=HAND))
    image = world.camera.render(state=state)
    pts = np.array(image.landmarks_px)
    assert pts.shape == (21, 2)
    assert np.all((pts >= 0) & (pts < (1280, 720)))
    u, v = expected_pixel(state, HAND)
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2
    assert np.abs(centre - (u, v)).max() < 6.0
    size = (pts.max(axis=0) - pts.min(axis=0)).max()
    assert size == pytest.approx(F * 0.19 / math.dist(HAND, (1.8, 0.0, 1.05)), rel=0.12)
    # The skeleton is drawn, for people watching the stream.
    blank = world.camera.render(state=state, display=Display(gesture=None, hand_m=HAND))
    assert blank.landmarks_px == []  # template mode, no hand up
    assert np.abs(image.bgr.astype(int) - blank.bgr.astype(int)).sum() > 0


def test_template_pointing_direction_in_the_unmirrored_image(tmp_path: Path) -> None:
    state = state_at(2.0, 0.0, 1.0)
    cam = SimCamera(lambda: state, templates=LandmarkTemplates.load(), config=EXACT)
    for gesture, sign in (("point_left_user", 1), ("point_right_user", -1)):
        image = cam.render(display=Display(gesture=gesture, show_id=1, hand_m=HAND))
        pts = np.array(image.landmarks_px)
        assert sign * (pts[8, 0] - pts[0, 0]) > 20  # index tip beyond the wrist, toward image right for left
    image = cam.render(display=Display(gesture="pointing_up", show_id=1, hand_m=HAND))
    pts = np.array(image.landmarks_px)
    assert pts[8, 1] < pts[0, 1] - 20


def test_photo_mode_leaves_landmarks_px_unset(tmp_path: Path) -> None:
    data = fake_photos(tmp_path)
    state = state_at(2.0, 0.0, 1.0)
    cam = SimCamera.create(lambda: state, data, "auto")
    assert cam.imagery == "photos"
    cam.set_display(Display(gesture="fist", show_id=1, hand_m=HAND))
    assert cam.render().landmarks_px is None


def test_read_paces_frames_at_fps(tmp_path: Path) -> None:
    now = [0]
    state = state_at(2.0, 0.0, 1.0)
    cam = SimCamera(lambda: state, templates=LandmarkTemplates.load(), config=SimCameraConfig(fps=30),
                    clock_ns=lambda: now[0])
    frames = []
    for ms in range(1000):  # one simulated second, read every millisecond
        now[0] = ms * 1_000_000
        image = cam.read()
        if image is not None:
            frames.append(image.capture_ns)
    assert len(frames) in (30, 31, 32)
    assert np.all(np.abs(np.diff(frames)[1:] - 1e9 / 30) <= 1_000_000)  # steady after the first

    # A loop at the camera's own rate with a few ms of jitter either way gets every frame.
    cam = SimCamera(lambda: state, templates=LandmarkTemplates.load(), config=SimCameraConfig(fps=30),
                    clock_ns=lambda: now[0])
    jitter = np.random.default_rng(0).uniform(-5e6, 5e6, size=60)
    got = 0
    for k in range(60):
        now[0] = int(10e9 + k * 1e9 / 30 + jitter[k])
        got += cam.read() is not None
    assert got == 60

    # A reader that falls behind gets the next frame at once, not a burst of missed ones.
    now[0] += 500_000_000
    assert cam.read() is not None and cam.read() is None
    now[0] += 10_000_000
    assert cam.read() is None


def test_a_landed_drone_still_sees_the_operators_lowered_hand() -> None:
    scenario = parse_scenario("name: t\nstart: {distance_m: 1.8}\n"
                              "steps: [{gesture: thumbs_up, command: takeoff}]")
    op = ScenarioOperator(scenario, OperatorConfig(start_delay_s=0.0))
    state = state_at(1.8, 0.0, 0.0)
    display = op.update(0.0, state)
    assert display.gesture == "thumbs_up" and display.hand_m[2] < 1.0
    cam = SimCamera(lambda: state, templates=LandmarkTemplates.load())
    cam.set_display(display)
    assert len(cam.render().landmarks_px or []) == 21
    assert cam.last_truth is not None and cam.last_truth.in_frame
    # In flight at hand height, the hand goes back beside the head.
    assert op.update(0.1, state_at(1.8, 0.0, 1.3)).hand_m[2] == pytest.approx(1.5)


@pytest.mark.skipif(not photos_available(default_data_dir()), reason="no hand photos in SKYHAND_DATA")
def test_real_photos_are_scaled_to_the_range_model() -> None:
    state = state_at(2.2, 0.3, 1.2)
    cam = SimCamera(lambda: state, photos=PhotoLibrary(default_data_dir(), seed=5), config=EXACT)
    for gesture in ("open_palm", "fist", "thumbs_up", "point_right_user"):
        cam.set_display(Display(gesture=gesture, show_id=1, hand_m=HAND))
        cam.render()
        t = cam.last_truth
        assert t is not None and t.photo is not None and t.in_frame
        along = t.box_px[2] if gesture.startswith("point_") else t.box_px[3]
        assert along == pytest.approx(F * (0.10 if gesture == "fist" else 0.19) / t.distance_m, abs=1.0)


def test_context_padding_surrounds_the_photo_but_not_the_hand_box(tmp_path: Path) -> None:
    data = fake_photos(tmp_path, colour=MAGENTA)
    state = state_at(2.0, 0.0, 1.5)
    display = Display(gesture="open_palm", show_id=1, hand_m=HAND)
    cams = [SimCamera(lambda: state, photos=PhotoLibrary(data, seed=0), seed=0,
                      config=EXACT.model_copy(update={"context_pad_frac": pad})) for pad in (0.0, 0.5)]
    frames = [cam.render(display=display).bgr for cam in cams]
    assert cams[0].last_truth.box_px == cams[1].last_truth.box_px
    # the photo's edge colour now reaches beyond the hand box, fading out
    plain, padded = (int(colour_mask(f, MAGENTA, tol=120).sum()) for f in frames)
    assert padded > 1.5 * plain
