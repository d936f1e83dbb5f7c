"""The compared methods (offline/methods): skeleton drawing, hand crop, skin mask, networks, the
method interface, the shared range detections, and bench/compare_methods.py --quick."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from offline import dataset as ds
from offline.methods import base, data, render
from shared.config import REPO_ROOT, data_dir
from shared.vocabulary import PHOTO_GESTURES

# A g01 "Open" palm of the landmarks CSV (kz42, mirrored convention), as in test_evaluate.py.
OPEN_PALM_ROW = (
    "0.0000,0.0000,0.2008,-0.0512,0.3661,-0.1811,0.4843,-0.3071,0.5945,-0.3819,0.2638,-0.4606,0.3425,-0.6575,"
    "0.3937,-0.7835,0.4291,-0.9016,0.1496,-0.5000,0.1969,-0.7244,0.2323,-0.8740,0.2559,-1.0000,0.0354,-0.4882,"
    "0.0315,-0.7047,0.0354,-0.8504,0.0394,-0.9764,-0.0748,-0.4291,-0.1457,-0.5787,-0.1850,-0.6850,-0.2205,-0.7874"
)
TASK = REPO_ROOT / "models" / "hand_landmarker.task"


def palm_points(scale: float = 100.0, origin: tuple[float, float] = (300.0, 400.0)) -> np.ndarray:
    """The fixture palm as 21 pixel points of an unmirrored image (x negated back), wrist at `origin`."""
    v = np.array([float(s) for s in OPEN_PALM_ROW.split(",")]).reshape(21, 2)
    return np.stack([origin[0] - v[:, 0] * scale, origin[1] + v[:, 1] * scale], axis=1)


def fist_points(scale: float = 100.0, origin: tuple[float, float] = (300.0, 400.0)) -> np.ndarray:
    """The palm with every finger folded onto its knuckle (a crude fist)."""
    p = palm_points(scale, origin)
    for knuckle in (5, 9, 13, 17):
        for j in range(1, 4):
            p[knuckle + j] = p[knuckle] + (p[0] - p[knuckle]) * 0.1 * j
    return p


# -- skeleton ---------------------------------------------------------------------------------------------------


def test_skeleton_is_deterministic_and_has_the_papers_shape():
    a = render.draw_skeleton(palm_points())
    b = render.draw_skeleton(palm_points())
    assert a.shape == (224, 224, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert (a > 0).any(axis=2).mean() > 0.03  # something was drawn


def test_skeleton_landmarks_land_inside_the_image_and_are_drawn():
    pts = palm_points()
    q = render.skeleton_points(pts)
    m = render.SKELETON_MARGIN * render.SKELETON_SIZE
    assert q.min() >= m - 1e-9 and q.max() <= render.SKELETON_SIZE - m + 1e-9
    # The longer side of the landmark box fills the image less the margins; it is centred.
    span = q.max(axis=0) - q.min(axis=0)
    assert span.max() == pytest.approx(render.SKELETON_SIZE * (1 - 2 * render.SKELETON_MARGIN))
    assert (q.max(axis=0) + q.min(axis=0)) / 2 == pytest.approx([112.0, 112.0])
    img = render.draw_skeleton(pts)
    for x, y in np.round(q).astype(int):
        assert tuple(img[y, x]) == render.JOINT_COLOUR
    border = int(m) - 5
    assert not img[:border].any() and not img[-border:].any()


def test_skeleton_is_scale_and_position_invariant_but_not_shape_blind():
    a = render.draw_skeleton(palm_points(100.0, (300.0, 400.0)))
    b = render.draw_skeleton(palm_points(23.7, (1011.3, 95.2)))  # small hand elsewhere in a big frame
    differ = np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 8
    assert differ.mean() < 0.002
    c = render.draw_skeleton(fist_points())
    assert (np.abs(a.astype(int) - c.astype(int)).max(axis=2) > 8).mean() > 0.02


def test_skeleton_rejects_bad_points():
    with pytest.raises(ValueError):
        render.draw_skeleton(np.zeros((20, 2)))
    bad = palm_points()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError):
        render.draw_skeleton(bad)


# -- crop -------------------------------------------------------------------------------------------------------


def test_square_window_is_centred_and_padded():
    x0, y0, s = render.square_window((100, 50, 40, 80), pad=0.25)
    assert s == 120
    assert (x0 + s / 2, y0 + s / 2) == (120, 90)
    assert render.square_window((10, 10, 1, 1), pad=0.25)[2] == 8  # never smaller than 8 px


def test_hand_crop_cuts_the_box_and_blacks_out_beyond_the_frame():
    img = np.zeros((200, 300, 3), np.uint8)
    img[:, :] = (0, 0, 255)
    img[80:120, 130:170] = (255, 0, 0)  # the "hand": a 40×40 red square
    crop = render.hand_crop(img, (130, 80, 40, 40), size=96, pad=0.25)
    assert crop.shape == (96, 96, 3)
    assert tuple(crop[48, 48]) == (255, 0, 0)
    # 40 px box in a 60 px window: the red square spans the middle 2/3 of the crop.
    red = (crop[..., 0] > 200) & (crop[..., 2] < 50)
    assert red.mean() == pytest.approx((40 / 60) ** 2, abs=0.04)
    assert tuple(crop[3, 3]) == (0, 0, 255)
    edge = render.hand_crop(img, (0, 0, 20, 20), size=32, pad=0.25)  # window sticks out at top-left
    assert not edge[0, 0].any() and tuple(edge[-1, -1]) == (0, 0, 255)


# -- skin -------------------------------------------------------------------------------------------------------


def test_skin_mask_finds_a_skin_disc_on_a_blue_background():
    img = np.full((120, 120, 3), (40, 70, 160), np.uint8)  # blue-grey background (RGB)
    cv2.circle(img, (60, 60), 30, (224, 172, 140), -1)  # a light skin tone
    cv2.circle(img, (20, 100), 8, (141, 85, 36), -1)  # a darker skin tone
    disc = np.zeros((120, 120), bool)
    cv2.circle(disc.view(np.uint8), (60, 60), 30, 1, -1)
    m = render.skin_mask(img)
    assert m[disc].mean() > 0.97
    assert m[10:40, 90:118].sum() == 0  # background corner
    assert m[100, 20]
    seg = render.skin_segment(img)
    assert not seg[~m].any() and np.array_equal(seg[m], img[m])


def test_skin_mask_ignores_green_and_blue():
    img = np.zeros((40, 80, 3), np.uint8)
    img[:, :40] = (30, 200, 40)
    img[:, 40:] = (20, 40, 230)
    assert not render.skin_mask(img).any()


# -- hands, photo geometry, range -------------------------------------------------------------------------------


def test_hand_from_points_and_from_a_pipeline_result():
    pts = palm_points()
    h = base.Hand.from_points(pts)
    assert h.box_px == pytest.approx((pts[:, 0].min(), pts[:, 1].min(), np.ptp(pts[:, 0]), np.ptp(pts[:, 1])))

    class Result:
        def __init__(self) -> None:
            self.landmarks = [(x / 640, y / 480, 0.0) for x, y in pts]
            self.box_px = h.box_px

    r = base.Hand.from_result(Result(), (640, 480))
    assert np.allclose(r.points_px[:, :2], pts) and not r.points_px[:, 2].any()
    with pytest.raises(ValueError):
        base.Hand.from_points(np.zeros((5, 2)))


@pytest.mark.parametrize("attempt", range(len(ds.PREP_CASCADE)))
def test_prep_attempt_reads_the_preparation_back_from_the_landmarks(attempt):
    hand_px, pad = ds.PREP_CASCADE[attempt]
    side, centre = data.prep_geometry(hand_px, pad)
    img = np.full((90, 60, 3), 128, np.uint8)
    assert ds.prepare_crop(img, hand_px, pad).shape[:2] == (side, side)
    # A hand drawn over the photo's area, a little off centre.
    pts = (palm_points(hand_px * 0.6, (0, 0)) - palm_points(hand_px * 0.6, (0, 0)).mean(axis=0)) + centre + 12
    assert data.prep_attempt(pts) == attempt
    xyz = np.concatenate([pts, np.linspace(-5, 5, 21)[:, None]], axis=1)  # as the cache stores them, with z
    s = data.photo_sample(img, xyz)
    assert s.crop.shape == (render.CROP_SIZE, render.CROP_SIZE, 3) and np.array_equal(s.points_px, xyz)


def _detections(hand_boxes: list[tuple[float, float, float, float]], centre=(100.0, 100.0), box_h=40.0):
    m = len(hand_boxes)
    return data.RangeDetections(
        distance=np.array([2.0]), truth=np.array(["fist"]), centre=np.array([centre]), box_h=np.array([box_h]),
        first=np.array([0]), count=np.array([m]), points=np.zeros((m, 21, 3)),
        boxes=np.array(hand_boxes, dtype=np.float64).reshape(m, 4), crops=np.zeros((m, 8, 8, 3), np.uint8),
        pipe_gesture=np.array(["fist"] * m), pipe_score=np.ones(m), skipped={2.0: 3},
    )


def test_range_predictions_take_the_hand_nearest_the_labelled_box():
    det = _detections([(400, 400, 40, 40), (85, 80, 30, 40)])
    assert data.range_predictions(det, [("open_palm", 0.9), ("fist", 0.8)]) == (["fist"], [0.8])
    far = _detections([(400, 400, 40, 40)])
    assert data.range_predictions(far, [("fist", 0.9)]) == (["none"], [0.0])
    assert data.range_predictions(_detections([]), []) == (["none"], [0.0])


def test_range_detections_cache_round_trip_and_key(tmp_path):
    det = _detections([(85, 80, 30, 40)])
    f = tmp_path / "r.npz"
    det.save(f, "k1")
    back = data.RangeDetections.load(f, "k1")
    assert back is not None and np.array_equal(back.boxes, det.boxes) and back.skipped == {2.0: 3}
    assert back.points.shape == (1, 21, 3)
    assert data.RangeDetections.load(f, "other-key") is None


# -- networks and the method interface (torch) -----------------------------------------------------------------


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny models on two shared cores: one thread (two threads made a step up to 200× slower under load)."""
    torch = sys.modules.get("torch")
    if torch is None:
        try:
            import torch
        except ImportError:
            yield
            return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_network_forward_shapes():
    torch = pytest.importorskip("torch")
    from offline.methods.nets import KeypointMLP, PaperCNN

    assert KeypointMLP(7)(torch.zeros(5, 42)).shape == (5, 7)
    assert PaperCNN(7, 224, (4, 8, 16, 32))(torch.zeros(2, 3, 224, 224)).shape == (2, 7)
    assert PaperCNN(7, 96, (8, 16, 32, 64))(torch.zeros(3, 3, 96, 96)).shape == (3, 7)
    with pytest.raises(ValueError):
        PaperCNN(7, 100)
    convs = [m for m in PaperCNN(7, 96).modules() if isinstance(m, torch.nn.Conv2d)]
    pools = [m for m in PaperCNN(7, 96).modules() if isinstance(m, torch.nn.MaxPool2d)]
    dense = [m for m in PaperCNN(7, 96).modules() if isinstance(m, torch.nn.Linear)]
    drops = [m for m in PaperCNN(7, 96).modules() if isinstance(m, torch.nn.Dropout)]
    assert (len(convs), len(pools), len(dense), [d.p for d in drops]) == (4, 4, 2, [0.4])


def _frame_and_hand() -> tuple[np.ndarray, base.Hand]:
    frame = np.full((480, 640, 3), (60, 90, 150), np.uint8)
    pts = palm_points(60.0, (320.0, 330.0))
    for a, b in [(0, 5), (5, 8), (9, 12), (13, 16), (17, 20), (0, 17), (1, 4)]:
        cv2.line(frame, tuple(int(v) for v in pts[a]), tuple(int(v) for v in pts[b]), (224, 172, 140), 9)
    return frame, base.Hand.from_points(pts)


def test_every_trained_method_classifies_a_hand_through_the_interface():
    torch = pytest.importorskip("torch")
    from offline.methods import compared as cm

    torch.manual_seed(0)
    frame, hand = _frame_and_hand()
    sample = base.make_sample(frame, hand)
    shapes = {"mlp": (42,), "skeleton_cnn": (224, 224, 3), "crop_cnn": (96, 96, 3), "skin_cnn": (96, 96, 3)}
    assert set(shapes) == set(cm.TRAINED_BY_KEY)
    for key, cls in cm.TRAINED_BY_KEY.items():
        m = cls()
        x = m.features(sample)
        assert x.shape == shapes[key], key
        label, score = m.classify(frame, hand)
        assert label in m.labels == PHOTO_GESTURES and 0.0 < score <= 1.0
        probs = m.probabilities(x[None])
        assert probs.shape == (1, 7) and probs.sum() == pytest.approx(1.0, abs=1e-5)
        assert (label, pytest.approx(score)) == (m.labels[int(np.argmax(probs))], float(probs.max()))
    skin = cm.SkinCNNMethod().features(sample)
    assert (skin.sum(axis=2) == 0).mean() > 0.5 and skin.any()  # background gone, the drawn hand kept


def test_mlp_learns_palm_vs_fist_and_survives_save_and_load(tmp_path):
    pytest.importorskip("torch")
    from offline.methods import compared as cm

    rng = np.random.default_rng(0)

    def samples(n: int) -> tuple[list[base.HandSample], np.ndarray]:
        out, y = [], []
        for i in range(n):
            pts = (palm_points if i % 2 == 0 else fist_points)(rng.uniform(30, 150), tuple(rng.uniform(100, 500, 2)))
            out.append(base.HandSample(pts + rng.normal(0, 1.0, pts.shape), np.zeros((4, 4, 3), np.uint8)))
            y.append(0 if i % 2 == 0 else 1)
        return out, np.array(y)

    tr, ytr = samples(200)
    va, yva = samples(40)
    m = cm.MLPMethod()
    rep = m.fit(tr, ytr, va, yva, cm.FitConfig(max_epochs=60, patience=60, batch=32))
    assert rep.best_val_acc >= 0.95 and rep.epochs == 60 and len(rep.history) == 60
    assert [lab for lab, _ in m.predict_samples(va)] == [m.labels[int(v)] for v in yva]
    m.save(tmp_path / "mlp.pt", {"train_key": "abc"})
    back, meta = cm.MLPMethod.load(tmp_path / "mlp.pt")
    x = np.stack([back.features(s) for s in va])
    assert meta == {"train_key": "abc"} and np.allclose(back.probabilities(x), m.probabilities(x))
    with pytest.raises(ValueError):
        cm.CropCNNMethod.load(tmp_path / "mlp.pt")


def test_skyhand_row_is_the_production_classifier_on_the_same_landmarks():
    pytest.importorskip("torch")
    from offline.methods import compared as cm
    from services.vision_worker.classifier import GestureClassifier
    from services.vision_worker.features import hand_features

    if not (REPO_ROOT / "models" / "gesture_classifier.onnx").is_file():
        pytest.skip("no production model")
    frame, hand = _frame_and_hand()
    m = cm.SkyhandMethod()
    # What the pipeline feeds the model: kz42 and MediaPipe's depth.
    want = GestureClassifier().predict(hand_features(hand.points_px, mirrored=False)[None])[0]
    label, score = m.classify(frame, hand)
    assert label == want[0] and score == pytest.approx(want[1])
    assert label == "open_palm"


# -- the bench ---------------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.skipif(data_dir() is None or not TASK.is_file(), reason="needs the shared data and models/")
def test_bench_quick_runs_and_ends_with_key_values(tmp_path: Path):
    pytest.importorskip("torch")
    r = subprocess.run([sys.executable, str(REPO_ROOT / "bench" / "compare_methods.py"), "--quick", "--quiet",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert r.returncode == 0, r.stderr[-2000:]
    pairs = dict(kv.split("=", 1) for kv in r.stdout.strip().splitlines()[-1].split())
    for key in ("mlp", "skeleton_cnn", "crop_cnn", "skin_cnn", "skyhand"):
        assert 0.0 <= float(pairs[f"{key}_acc"]) <= 1.0
        assert f"{key}_acc@5" in pairs
    assert (tmp_path / "accuracy_vs_distance.png").stat().st_size > 1000
    assert "| 2. skeleton image → CNN (paper) |" in (tmp_path / "comparison_table.md").read_text()
