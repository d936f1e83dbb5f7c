"""Depth input (kz42+z), the label/geometry consistency rule, user classes from `skyhand train --extra`, and
`skyhand eval --card`: small, fast fixtures (the training test runs 1 epoch on a few hundred synthetic rows)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from landmark_rows import OPEN_PALM_ROW, POINT_LEFT_ROW

from offline import dataset as ds
from offline import evaluate as ev
from offline import shape_model as S
from services.vision_worker import features as F
from services.vision_worker.classifier import GestureClassifier
from shared.config import REPO_ROOT
from shared.vocabulary import GESTURES

HEADER = ["source", "group", "label_raw", "target", "mirrored_frame", *ds.KZ42_COLUMNS]
MODELS = REPO_ROOT / "models"


def row(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split(",")], dtype=np.float32)


def palm_px(z_tips: float) -> np.ndarray:
    """The open-palm row as (21, 3) pixels with a depth profile: finger tips z_tips (× hand size) from the wrist."""
    xy = row(OPEN_PALM_ROW).reshape(21, 2).astype(np.float64) * 150 + (400, 300)
    z = np.zeros(21)
    z[[4, 8, 12, 16, 20]] = z_tips * 150
    z[[3, 7, 11, 15, 19]] = z_tips * 100
    return np.column_stack([xy, z])


# -- features --------------------------------------------------------------------------------------------------


def test_hand_features_layout() -> None:
    pts = palm_px(-0.2)
    f = F.hand_features(pts, mirrored=False)
    assert f.shape == (F.N_INPUT,) and f.dtype == np.float32
    np.testing.assert_array_equal(f[: F.N_FEATURES], F.kz42_features(pts, mirrored=False))
    peak = np.abs(pts[:, :2] - pts[0, :2]).max()
    np.testing.assert_allclose(f[F.N_FEATURES : F.N_FEATURES + F.N_Z], (pts[:, 2] - pts[0, 2]) / peak, atol=1e-6)
    assert f[-1] == 1.0
    # Mirroring changes x only, never depth.
    g = F.hand_features(pts, mirrored=True)
    np.testing.assert_array_equal(g[F.N_FEATURES :], f[F.N_FEATURES :])
    # No depth given: zeros and flag 0, same as padding the kz42 row.
    h = F.hand_features(pts[:, :2], mirrored=False)
    assert h[-1] == 0.0 and not h[F.N_FEATURES :].any()
    np.testing.assert_array_equal(F.pad_to_input(f[None, : F.N_FEATURES])[0], h)
    assert F.hand_batch([], mirrored=False).shape == (0, F.N_INPUT)
    with pytest.raises(ValueError):
        F.pad_to_input(np.zeros((2, 50)))


def test_shape_features_with_depth() -> None:
    f = F.hand_features(palm_px(-0.2), mirrored=False)[None]
    s = S.shape_features(f)
    assert s.shape == (1, S.N_SHAPE_FEATURES_Z)
    np.testing.assert_allclose(s[0, : S.N_SHAPE_FEATURES], S.shape_features(f[:, : F.N_FEATURES])[0], atol=1e-6)
    assert s[0, -1] == 1.0 and s[0, S.N_SHAPE_FEATURES + 8] < 0  # index tip nearer the camera than the wrist
    flat = f.copy()
    flat[0, -1] = 0.0
    assert not S.shape_features(flat)[0, S.N_SHAPE_FEATURES :].any()  # flag 0: depth ignored


# -- the consistency rule --------------------------------------------------------------------------------------


def test_geometry_consistency_rule() -> None:
    palm, point = row(OPEN_PALM_ROW), row(POINT_LEFT_ROW)
    x = np.stack([palm, palm, palm, point, point, point, palm])
    targets = ["open_palm", "fist", "pointing_any", "point_left_user", "open_palm", "victory", "other"]
    assert ds.geometry_consistent(x, targets).tolist() == [True, False, False, True, False, False, True]
    assert ds.fingers_extended(palm[None]).tolist() == [[True, True, True, True]]


def write_rows(path: Path, rows: list[tuple[str, str, str, str]]) -> None:
    """rows: (group, target, mirrored_frame, 42 comma-separated values)."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for g, t, m, values in rows:
            w.writerow(["test", g, t, t, m, *values.split(",")])


def test_reader_new_labels_and_exclusion(tmp_path: Path) -> None:
    path = tmp_path / "u.csv"
    write_rows(path, [("u1", "wave", "1", OPEN_PALM_ROW), ("u1", "fist", "1", OPEN_PALM_ROW),
                      ("u1", "open_palm", "0", OPEN_PALM_ROW)])
    with pytest.raises(ds.DataError, match="unexpected target 'wave'"):
        ds.read_landmarks_csv(path)
    r = ds.read_landmarks_csv(path, allow_new_labels=True, exclude_inconsistent=True)
    assert r.target.tolist() == ["wave", "open_palm"] and r.skipped == {"geometry_inconsistent": 1}
    # mirrored_frame=0: x negated into the mirrored convention.
    np.testing.assert_allclose(r.x[1, 0::2], -row(OPEN_PALM_ROW)[0::2], atol=1e-6)
    for bad in ("Wave", "none", "two words"):
        write_rows(path, [("u1", bad, "1", OPEN_PALM_ROW)])
        with pytest.raises(ds.DataError):
            ds.read_landmarks_csv(path, allow_new_labels=True)


# -- the committed model uses depth ------------------------------------------------------------------------------


def test_committed_model_takes_depth_and_kz42() -> None:
    clf = GestureClassifier(MODELS / "gesture_classifier.onnx")
    assert clf.uses_depth
    palm = F.hand_features(palm_px(-0.25), mirrored=False)
    back = F.hand_features(palm_px(+0.25), mirrored=False)
    p_palm, p_back = clf.probabilities(np.stack([palm, back]))
    other = clf.labels.index("other")
    assert clf.labels[int(np.argmax(p_palm))] == "open_palm"
    assert p_back[other] > p_palm[other] + 0.2, (p_palm, p_back)  # fingers curling away: the back of the hand
    # A 42-wide kz42 row means "no depth" (flag 0).
    np.testing.assert_allclose(clf.probabilities(palm[: F.N_FEATURES]),
                               clf.probabilities(F.pad_to_input(palm[None, : F.N_FEATURES])), atol=1e-6)


# -- skyhand train --extra ---------------------------------------------------------------------------------------


def test_train_extra_adds_a_user_class(tmp_path: Path) -> None:
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from offline import train

    rng = np.random.default_rng(0)

    def jitter(text: str) -> str:
        v = row(text).reshape(21, 2) * (1 + rng.uniform(-0.05, 0.05, 2)) + rng.normal(0, 0.01, (21, 2))
        v -= v[0]
        return ",".join(f"{a:.4f}" for a in F.normalize_kz42(v.reshape(1, 42))[0])

    data = tmp_path / "data"
    (data / "landmarks").mkdir(parents=True)
    base = [(f"g{k}", "open_palm", "1", jitter(OPEN_PALM_ROW)) for k in range(5) for _ in range(30)]
    base += [(f"g{k}", "point_left_user", "1", jitter(POINT_LEFT_ROW)) for k in range(5) for _ in range(30)]
    write_rows(data / "landmarks" / "landmarks_kz42.csv", base)
    # The user's "wave": a pointing hand logged unmirrored (so x negated), under a new name.
    mirrored_point = ",".join(f"{-v if i % 2 == 0 else v:.4f}" for i, v in enumerate(row(POINT_LEFT_ROW)))
    user = [("me", "wave", "0", jitter(mirrored_point)) for _ in range(40)]
    extra = tmp_path / "mine.csv"
    write_rows(extra, user)
    out = tmp_path / "models"
    rc = train.main(["--data", str(data), "--no-photos", "--epochs", "1", "--quiet", "--extra", str(extra),
                     "--out", str(out), "--cv-out", str(tmp_path / "cv")])
    assert rc == 0
    labels = json.loads((out / "gesture_labels.json").read_text())
    assert labels == [*GESTURES, "wave"]
    card = json.loads((out / "gesture_model_card.json").read_text())
    assert card["labels"] == labels and card["data"]["extra"]["new_labels"] == ["wave"]
    assert card["data"]["extra"]["groups"] == ["extra:me"]
    clf = GestureClassifier(out / "gesture_classifier.onnx")
    p = clf.probabilities(row(POINT_LEFT_ROW))
    assert p.shape == (1, len(GESTURES) + 1)
    np.testing.assert_allclose(p.sum(), 1.0, atol=1e-5)
    # Fold models carry the grown labels too, and list the extra group as held out by one of them.
    held = [json.loads((d / "heldout_groups.json").read_text()) for d in sorted((tmp_path / "cv").glob("fold*"))]
    assert sum("extra:me" in h for h in held) == 1
    assert json.loads(next((tmp_path / "cv").glob("fold*/gesture_labels.json")).read_text()) == labels


def test_train_command_line_builds_the_options_with_their_own_defaults() -> None:
    from offline import train

    parse = train.build_parser().parse_args
    assert train.train_options(parse([])) == train.TrainOptions()
    assert train.TrainOptions().config() == train.TrainConfig()
    got = train.train_options(parse(["--no-photos", "--no-cv", "--epochs", "3", "--ensemble", "2", "--extra", "a.csv",
                                     "--extra", "b.csv", "--view-tilt", "20", "--small-photos"]))
    assert got == train.TrainOptions(photos=False, cross_validate=False, epochs=3, ensemble=2, view_tilt_deg=20.0,
                                     extra=(Path("a.csv"), Path("b.csv")), small_photos=True)
    # Small copies are of the photos: without photos there are none.
    assert got.config() == train.TrainConfig(epochs=3, ensemble=2, view_tilt_deg=20.0)
    assert train.TrainOptions(small_photos=True).config().small_photo_heights == train.SMALL_PHOTO_HEIGHTS


def test_eval_card_refuses_another_model(tmp_path: Path, capsys) -> None:
    csv_path = tmp_path / "l.csv"
    write_rows(csv_path, [("g1", "open_palm", "1", OPEN_PALM_ROW)])
    card = tmp_path / "card.json"
    card.write_text(json.dumps({"model_hash": "000000000000"}))
    assert ev.main(["landmarks", str(csv_path), "--card", str(card)]) == 2
    assert "describes model" in capsys.readouterr().err
    clf = GestureClassifier(MODELS / "gesture_classifier.onnx")
    card.write_text(json.dumps({"model_hash": clf.model_hash, "evaluation": {"results": {}}}))
    assert ev.main(["landmarks", str(csv_path), "--card", str(card)]) == 0
    res = json.loads(card.read_text())["evaluation"]["results"]
    assert res["landmarks:l.csv"]["overall"]["n"] == 1


def test_augment_keeps_depth_where_the_label_needs_it() -> None:
    pytest.importorskip("torch")
    from offline import train

    f = np.stack([F.hand_features(palm_px(-0.2), mirrored=False)] * 4)
    cfg = train.TrainConfig(z_drop=1.0)
    out = train.augment(f, cfg, np.random.default_rng(0), keep_depth=np.array([True, False, True, False]))
    assert out.shape == f.shape
    assert out[:, -1].tolist() == [1.0, 0.0, 1.0, 0.0]
    assert not out[[1, 3], F.N_FEATURES :].any()
    assert np.abs(out[:, : F.N_FEATURES]).max(axis=1) == pytest.approx(np.ones(4))  # still kz42-normalised


def test_out_of_plane_turn_is_a_rotation_of_hands_with_depth() -> None:
    pytest.importorskip("torch")
    from offline import train

    with_depth = np.stack([F.hand_features(palm_px(z), mirrored=False) for z in (-0.4, -0.2, 0.0, 0.3)])
    flat = F.pad_to_input(row(OPEN_PALM_ROW)[None, :])
    f = np.concatenate([with_depth, flat])
    out = train.turn_out_of_plane(f, 40.0, np.random.default_rng(1))
    np.testing.assert_array_equal(out[-1], f[-1])  # no depth: nothing to turn
    assert np.abs(out[:-1, : F.N_FEATURES]).max(axis=1) == pytest.approx(np.ones(4))  # kz42-normalised again

    def xyz(rows: np.ndarray) -> np.ndarray:
        return np.concatenate([rows[:, : F.N_FEATURES].reshape(-1, 21, 2),
                               rows[:, F.N_FEATURES : F.N_FEATURES + F.N_Z, None]], axis=2)

    before, after = xyz(f[:-1].astype(np.float64)), xyz(out[:-1])
    # A rotation about the wrist keeps every landmark's distance from it, up to the one new divisor per hand.
    r_before, r_after = np.linalg.norm(before, axis=2), np.linalg.norm(after, axis=2)
    np.testing.assert_allclose(r_after / r_after[:, 12:13], r_before / r_before[:, 12:13], rtol=1e-4)
    # ... and really turns the hand: the picture changes.
    assert not np.allclose(after[..., :2] / r_after[..., 12:13, None], before[..., :2] / r_before[..., 12:13, None],
                           atol=1e-2)


def test_synthetic_four_puts_the_thumb_inside_the_palm() -> None:
    pytest.importorskip("torch")
    from offline import train

    n = 20
    feat = np.stack([F.hand_features(palm_px(-0.2), mirrored=False)] * n)
    data = train.TrainSet(feat=feat, shape=np.full(n, S.SHAPES.index("palm")), label=np.full(n, "open_palm"),
                          source=np.full(n, "photo"), group=np.full(n, "photo"), fold=np.arange(n) % 5,
                          photo_hash=np.full(n, ""), needs_depth=np.zeros(n, dtype=bool))
    four = train.synthetic_four(data, np.random.default_rng(0), share=1.0)
    assert len(four.label) == n and set(four.label.tolist()) == {"other"}
    assert (four.shape == S.SHAPES.index("other")).all() and (four.fold == data.fold).all()
    p = four.feat[:, : F.N_FEATURES].reshape(-1, 21, 2)
    v = p[:, 17] - p[:, 5]
    t = ((p[:, 4] - p[:, 5]) * v).sum(axis=1) / (v * v).sum(axis=1)
    assert ((t > 0.15) & (t < 0.9)).all(), t
    # The other fingers are untouched (up to the new normalisation).
    q = feat[:, : F.N_FEATURES].reshape(-1, 21, 2)
    ratio = p[:, 12, 1] / q[:, 12, 1]
    np.testing.assert_allclose(p[:, 5:], q[:, 5:] * ratio[:, None, None], atol=1e-5)


def test_pipeline_gives_the_classifier_depth_only_when_it_has_it() -> None:
    task = MODELS / "hand_landmarker.task"
    if not task.is_file():
        pytest.skip("models/hand_landmarker.task missing")
    from services.vision_worker.pipeline import HandPipeline

    class Capture:
        model_hash = sha256 = "0" * 12

        def __init__(self) -> None:
            self.labels = list(GESTURES)
            self.seen: list[np.ndarray] = []

        def predict(self, feats: np.ndarray) -> list[tuple[str, float]]:
            self.seen.append(feats)
            return [("other", 1.0)] * len(feats)

    cap = Capture()
    pts = palm_px(-0.2)
    with HandPipeline.composed(task, cap, roi_tracking=False) as p:  # type: ignore[arg-type]
        p.process_landmarks(pts[:, :2], (1280, 720))
        p.process_landmarks(pts, (1280, 720))
    no_depth, depth = cap.seen
    assert no_depth.shape == depth.shape == (1, F.N_INPUT)
    assert no_depth[0, -1] == 0.0 and depth[0, -1] == 1.0
    np.testing.assert_allclose(depth[0], F.hand_features(pts, mirrored=False), atol=1e-6)


def test_ensemble_onnx_matches_the_mean_of_its_members(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import onnxruntime as ort

    from offline import train
    from offline.gesture_onnx import export_onnx

    trainer = train._Trainer(train.TrainConfig(ensemble=3))
    torch.manual_seed(0)
    members = [trainer.build().eval() for _ in range(3)]
    path = tmp_path / "m.onnx"
    export_onnx(members, 1.3, path)
    feat = np.stack([F.hand_features(palm_px(z), mirrored=False) for z in (-0.3, -0.1, 0.0, 0.2)])
    feat[1, F.N_FEATURES :] = 0.0  # a row without depth
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(["probs"], {"features": feat})[0]
    logits = trainer.logits(members, feat)
    with torch.no_grad():
        x = torch.from_numpy(S.shape_features(feat))
        mean = np.mean([m(x).numpy() for m in members], axis=0)
    np.testing.assert_allclose(logits, mean, atol=1e-5)
    np.testing.assert_allclose(trainer.logits(members[0], feat), trainer.logits(members[:1], feat))
    np.testing.assert_allclose(got, train.label_probs(logits, feat, 1.3), atol=1e-5)
    # One member is the plain MLP: exported from a list of one or from the module itself, the same bytes.
    assert export_onnx(members[:1], 1.3, tmp_path / "a.onnx") == export_onnx(members[0], 1.3, tmp_path / "b.onnx")


def test_small_photo_copies_fall_in_their_photos_fold() -> None:
    pytest.importorskip("torch")
    from offline import train

    hashes = np.array([ds.content_hash(bytes([k])) for k in range(40)])
    pts = np.stack([palm_px(0.1)] * 40)
    pts[3] = np.nan  # no hand found: left out
    full = {"hash": hashes, "cls": np.full(40, "palm"), "split": np.full(40, "train"),
            "found": ~np.isnan(pts[:, 0, 0]), "points": pts}
    small = {**full, "hash": hashes[::-1], "points": pts[::-1], "found": full["found"][::-1]}
    a = train.photo_part(full, 5)
    b = train.photo_part(small, 5, source="photo_small")
    assert len(a.label) == len(b.label) == 39 and set(b.source.tolist()) == {"photo_small"}
    fold_of = dict(zip(a.photo_hash.tolist(), a.fold.tolist(), strict=True))
    assert len(set(a.fold.tolist())) > 1
    assert all(fold_of[h] == f for h, f in zip(b.photo_hash.tolist(), b.fold.tolist(), strict=True))
