"""`skyhand eval`: the metric maths, the class mapping, the range protocol, and the three commands on tiny fixtures."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from landmark_rows import OPEN_PALM_ROW, POINT_LEFT_ROW

from offline import dataset as ds
from offline import evaluate as ev
from shared.config import REPO_ROOT, data_dir
from shared.vocabulary import GESTURES, gesture_of_hagrid

DATA = data_dir()
TASK = REPO_ROOT / "models" / "hand_landmarker.task"
HEADER = ["source", "group", "label_raw", "target", "mirrored_frame", *ds.KZ42_COLUMNS]


def last_line_pairs(text: str) -> dict[str, str]:
    line = text.strip().splitlines()[-1]
    return dict(kv.split("=", 1) for kv in line.split())


# -- metric maths ---------------------------------------------------------------------------------------------------


def test_false_action_rate_definition() -> None:
    truths = ["fist", "fist", "fist", "other", "other", "other", "pointing_any", "pointing_any"]
    preds = ["fist", "open_palm", "none", "other", "victory", "none", "point_left_user", "fist"]
    rep = ev.score(truths, preds)
    o = rep["overall"]
    # Acting wrongly: fist→open_palm, other→victory, pointing_any→fist. A missed fist (none) is no false action.
    assert o["false_action_rate"] == pytest.approx(3 / 8, abs=1e-4)
    # Right: fist, other, other (no hand = correct rejection), pointing_any→point_left_user.
    assert o["accuracy"] == pytest.approx(4 / 8, abs=1e-4)
    assert o["n"] == 8 and o["no_hand"] == 2
    assert rep["confusion"]["truth"] == ["fist", "other", "pointing_any"]
    assert rep["confusion"]["pred"][-1] == "none"
    assert rep["per_class"]["point_left_user"]["precision"] == 1.0  # the pointing_any row counts for its class
    assert rep["per_class"]["fist"]["recall"] == pytest.approx(1 / 3, abs=1e-4)


def test_confidence_floor_turns_weak_commands_into_no_action() -> None:
    truths = ["other", "fist"]
    preds = ["fist", "fist"]
    rep = ev.score(truths, preds, [0.55, 0.9])
    assert rep["overall"]["false_action_rate"] == 0.5
    assert rep["overall"][f"false_action_rate_conf{ev.CONF_FLOOR}"] == 0.0
    assert rep["overall"][f"accuracy_conf{ev.CONF_FLOOR}"] == 1.0
    assert ev.gate(["fist", "none"], [0.1, 0.0], 0.6) == ["other", "none"]


def test_macro_f1_leaves_out_classes_without_support() -> None:
    rep = ev.score(["fist", "victory"], ["fist", "fist"])
    # fist: P 0.5 R 1 F1 2/3; victory: F1 0; nothing else has support.
    assert rep["overall"]["macro_f1"] == pytest.approx((2 / 3 + 0) / 2, abs=1e-4)


def test_hagrid_class_mapping() -> None:
    want = {"palm": "open_palm", "stop": "open_palm", "fist": "fist", "like": "thumbs_up", "dislike": "thumbs_down",
            "one": "pointing_up", "peace": "victory"}
    for name, label in want.items():
        assert gesture_of_hagrid(name) == label
    for name in ("call", "mute", "ok", "rock", "stop_inverted", "none", "no_gesture", "four", "two_up",
                 "peace_inverted", "three2"):
        assert gesture_of_hagrid(name) == "other", name
    assert ds.csv_target_label("unknown") is None
    assert ds.csv_target_label("pointing_any") == "pointing_any"
    with pytest.raises(ValueError):
        ds.csv_target_label("wave")


# -- range protocol maths ---------------------------------------------------------------------------------------------


def test_range_scale_follows_the_tello_camera() -> None:
    f = 640 / math.tan(math.radians(41.3))
    assert pytest.approx(f) == ev.FOCAL_PX
    assert f == pytest.approx(728.5, abs=0.1)
    # An open hand 0.19 m tall at 2 m is f·0.19/2 px tall; a fist is 0.10 m.
    assert ev.range_scale(100.0, "palm", 2.0) * 100.0 == pytest.approx(f * 0.19 / 2)
    assert ev.range_scale(100.0, "fist", 2.0) * 100.0 == pytest.approx(f * 0.10 / 2)
    assert ev.range_scale(45.0, "like", 1.0) > ev.MAX_UPSCALE  # 138 px wanted from 45 px: skipped
    assert ev.range_scale(50.0, "like", 1.0) < ev.MAX_UPSCALE  # from 50 px: 2.77×, kept


def test_range_frame_centres_small_images_and_crops_large_ones_around_the_hand() -> None:
    img = np.full((400, 600, 3), 200, np.uint8)
    frame, centre = ev.range_frame(img, (100, 100, 50, 80), 0.5)
    assert frame.shape == (720, 1280, 3)
    # 300×200 image centred: black around it, the box centre (125, 140)·0.5 offset by (490, 260).
    assert frame[0, 0].sum() == 0 and frame[360, 640].sum() == 600
    assert centre == pytest.approx((490 + 62.5, 260 + 70))
    big, c2 = ev.range_frame(img, (500, 300, 40, 40), 4.0)
    # 2400×1600 > frame: cropped around the hand box centre, which lands in the frame centre.
    assert c2 == pytest.approx((640, 360), abs=1)
    assert big[360, 640].sum() == 600


# -- the commands -----------------------------------------------------------------------------------------------------


def write_csv(path: Path, rows: list[tuple[str, str, str]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for group, target, values in rows:
            w.writerow(["test/repo", group, target, target, "1", *values.split(",")])


def test_landmarks_command_prints_the_contract_and_writes_json_and_png(tmp_path: Path, capsys) -> None:
    csv_path = tmp_path / "tiny.csv"
    write_csv(csv_path, [("g1", "open_palm", OPEN_PALM_ROW), ("g1", "point_left_user", POINT_LEFT_ROW),
                         ("g2", "unknown", OPEN_PALM_ROW), ("g2", "pointing_any", POINT_LEFT_ROW)])
    out = tmp_path / "rep" / "landmarks.json"
    assert ev.main(["landmarks", str(csv_path), "--json", str(out)]) == 0
    pairs = last_line_pairs(capsys.readouterr().out)
    assert {"accuracy", "macro_f1", "false_action_rate", "n"} <= set(pairs)
    assert pairs["n"] == "3"  # the unknown row is skipped
    rep = json.loads(out.read_text())
    assert rep["skipped_rows"] == {"unknown": 1}
    assert set(rep["per_class"]) == set(GESTURES) and "matrix" in rep["confusion"]
    assert out.with_suffix(".png").stat().st_size > 1000


def test_landmarks_command_respects_mirrored_frame(tmp_path: Path, capsys) -> None:
    """The same pointing row logged from an unmirrored frame has x negated: it must be read as the same gesture."""
    values = [float(v) for v in POINT_LEFT_ROW.split(",")]
    unmirrored = ",".join(f"{-v if i % 2 == 0 else v:.4f}" for i, v in enumerate(values))
    path = tmp_path / "m.csv"
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        w.writerow(["t", "g1", "x", "point_left_user", "1", *POINT_LEFT_ROW.split(",")])
        w.writerow(["t", "g1", "x", "point_left_user", "0", *unmirrored.split(",")])
    assert ev.main(["landmarks", str(path)]) == 0
    assert last_line_pairs(capsys.readouterr().out)["accuracy"] == "1.0000"


def test_landmarks_command_refuses_bad_input(tmp_path: Path, capsys) -> None:
    assert ev.main(["landmarks", str(tmp_path / "missing.csv")]) == 2
    assert "not found" in capsys.readouterr().err
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b,c\n1,2,3\n")
    assert ev.main(["landmarks", str(bad)]) == 2
    assert "landmarks_kz42 layout" in capsys.readouterr().err
    broken = tmp_path / "broken.csv"
    write_csv(broken, [("g1", "fist", OPEN_PALM_ROW.replace("0.2008", "abc", 1))])
    assert ev.main(["landmarks", str(broken)]) == 2
    assert "not a number" in capsys.readouterr().err
    photo = tmp_path / "hand.jpg"  # a photo given where the CSV goes
    photo.write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4)
    assert ev.main(["landmarks", str(photo)]) == 2
    assert "is not a text CSV" in capsys.readouterr().err
    scenes = tmp_path / "scenes"
    (scenes / "images").mkdir(parents=True)
    (scenes / "boxes.csv").write_bytes(b"image,class,x,y,w,h\n\xff\xfe\x00 not text\n")
    assert ev.main(["range", str(scenes)]) == 2
    assert "is not a text CSV (is it the scenes layout?)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ev.main(["range", str(tmp_path), "--distances", "1,-2"])


def test_command_line_builds_the_parameters_with_their_own_defaults(tmp_path: Path) -> None:
    """`skyhand eval` and a direct caller (a bench) mean the same by the defaults; the flags land in their fields."""
    parse = ev.build_parser().parse_args
    assert ev.eval_params(parse(["landmarks", "a.csv"])) == ev.LandmarksEval(csv=Path("a.csv"))
    assert ev.eval_params(parse(["photos", "p"])) == ev.PhotosEval(photos=Path("p"))
    assert ev.eval_params(parse(["range", "s"])) == ev.RangeEval(scenes=Path("s"))
    assert ev.eval_params(parse(["range", "s", "--distances", "2,5", "--frames", "30", "--pipeline", "tracking",
                                 "--num-hands", "1"])) == ev.RangeEval(scenes=Path("s"), distances=(2.0, 5.0),
                                                                       frames=30, pipeline="tracking", num_hands=1)
    assert ev.eval_params(parse(["landmarks", "a.csv", "--cv", "cv", "--exclude-inconsistent"])) == ev.LandmarksEval(
        csv=Path("a.csv"), cv=Path("cv"), exclude_inconsistent=True)
    with pytest.raises(ds.DataError, match="--limit-per-class"):
        ev.eval_params(parse(["photos", "p", "--limit-per-class", "-1"]))
    with pytest.raises(ValueError, match="unknown pipeline"):
        ev.RangeEval(scenes=Path("s"), pipeline="no-such-pipeline")
    params = ev.PhotosEval(photos=Path("p"))
    with pytest.raises(ValueError):
        params.frames = 5  # type: ignore[misc]  # frozen


def test_landmarks_are_scored_the_same_called_directly(tmp_path: Path, capsys) -> None:
    csv_path = tmp_path / "tiny.csv"
    write_csv(csv_path, [("g1", "open_palm", OPEN_PALM_ROW), ("g1", "point_left_user", POINT_LEFT_ROW)])
    assert ev.main(["landmarks", str(csv_path)]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert ev.summary_line(ev.eval_landmarks(ev.LandmarksEval(csv=csv_path))) == line


needs_data = pytest.mark.skipif(
    DATA is None or not (DATA / "photos").is_dir() or not TASK.is_file(),
    reason="shared data (SKYHAND_DATA) or models/hand_landmarker.task missing",
)


@needs_data
def test_photos_command_on_a_tiny_folder(tmp_path: Path, capsys) -> None:
    assert DATA is not None
    for cls in ("palm", "call"):
        (tmp_path / "p" / cls).mkdir(parents=True)
        for f in sorted((DATA / "photos" / cls).glob("*.jpg"))[:3]:
            shutil.copy(f, tmp_path / "p" / cls / f.name)
    out = tmp_path / "photos.json"
    args = ["photos", str(tmp_path / "p"), "--json", str(out), "--include-training", "--quiet"]
    assert ev.main([*args, "--limit-per-class", "2", "--seed", "3"]) == 0
    pairs = last_line_pairs(capsys.readouterr().out)
    assert pairs["n"] == "4"
    rep = json.loads(out.read_text())
    assert set(rep["per_hagrid_class"]) == {"palm", "call"}
    assert rep["confusion"]["truth"] == ["open_palm", "other"]
    assert out.with_suffix(".png").is_file()
    # A class folder with no photos at all is an error, not an empty report.
    assert ev.main(["photos", str(tmp_path / "nothing")]) == 2


@needs_data
def test_photos_command_leaves_out_training_photos(tmp_path: Path, capsys) -> None:
    """A photo listed in the model's training list is not scored unless asked (copies are found by content)."""
    assert DATA is not None
    src = sorted((DATA / "photos" / "fist").glob("*.jpg"))[:2]
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    for name in ("gesture_classifier.onnx", "gesture_labels.json"):
        shutil.copy(REPO_ROOT / "models" / name, model_dir / name)
    (model_dir / "gesture_train_photos.txt").write_text(ds.content_hash(src[0].read_bytes())[:12] + "\n")
    (tmp_path / "p" / "fist").mkdir(parents=True)
    for f in src:
        shutil.copy(f, tmp_path / "p" / "fist" / ("copy_" + f.name))
    assert ev.main(["photos", str(tmp_path / "p"), "--model", str(model_dir / "gesture_classifier.onnx"),
                    "--quiet"]) == 0
    assert last_line_pairs(capsys.readouterr().out)["n"] == "1"


@needs_data
def test_range_command_on_a_tiny_scenes_folder(tmp_path: Path, capsys) -> None:
    assert DATA is not None
    with (DATA / "scenes" / "boxes.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["class"] == "palm"][:1]
    (tmp_path / "s" / "images").mkdir(parents=True)
    shutil.copy(DATA / "scenes" / "images" / rows[0]["image"], tmp_path / "s" / "images" / rows[0]["image"])
    h = float(rows[0]["h"])
    with (tmp_path / "s" / "boxes.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "class", "x", "y", "w", "h", "source"])
        w.writerow([rows[0][k] for k in ("image", "class", "x", "y", "w", "h", "source")])
    # The distance at which this box would need exactly 4× upscaling must be skipped.
    d_skip = ev.FOCAL_PX * ev.HAND_HEIGHT_M / (4.0 * h)
    out = tmp_path / "range.json"
    assert ev.main(["range", str(tmp_path / "s"), "--distances", f"2,{d_skip:.4f}", "--json", str(out),
                    "--quiet"]) == 0
    pairs = last_line_pairs(capsys.readouterr().out)
    assert "acc@2" in pairs and f"acc@{float(f'{d_skip:.4f}'):g}" in pairs
    rep = json.loads(out.read_text())
    per = list(rep["per_distance"].values())
    assert per[0]["n"] == 1 and per[1]["n"] == 0 and per[1]["skipped_upscale"] == 1
    assert pairs["n"] == "1"
    (tmp_path / "s" / "boxes.csv").unlink()
    assert ev.main(["range", str(tmp_path / "s")]) == 2
    assert "boxes.csv" in capsys.readouterr().err


def test_prepare_crop_pads_to_a_square_with_replicated_edges() -> None:
    img = np.zeros((90, 60, 3), np.uint8)
    img[:, -1] = 255  # right edge white: replicated padding must carry it outwards
    out = ds.prepare_crop(img, 100, 1.0)
    assert out.shape[0] == out.shape[1] == 300
    assert out[150, -1].tolist() == [255, 255, 255] and out[150, 0].tolist() == [0, 0, 0]
    assert cv2.cvtColor(out, cv2.COLOR_BGR2GRAY).shape == (300, 300)


def test_small_hand_view_shrinks_the_photo_into_a_padded_window() -> None:
    img = np.zeros((140, 100, 3), np.uint8)
    img[:, :50] = 200  # left half light: the shrunk crop keeps it on the left, and padding extends it
    out = ds.small_hand_view(img, 28)
    # 28 px tall, so 20 wide, centred in a max(4 x 28, 160) = 160 px window.
    assert out.shape == (160, 160, 3)
    assert abs(int(out[80, 75, 0]) - 200) < 12 and int(out[80, 85, 0]) < 12
    assert abs(int(out[80, 0, 0]) - 200) < 12 and int(out[80, -1, 0]) < 12
    big = ds.small_hand_view(img, 46)
    assert big.shape == (184, 184, 3)
    assert ds.small_view_key(46) != ds.small_view_key(28) != ds.PREP_KEY
