import csv
import shutil

import cv2
import numpy as np
import pytest

from offline.dataset import read_landmarks_csv
from offline.record import RecordError, frames_from, landmark_row, record
from shared.config import data_dir, models_dir

needs_models = pytest.mark.skipif(not (models_dir() / "hand_landmarker.task").is_file(),
                                  reason="run `make models` first")
needs_data = pytest.mark.skipif(data_dir() is None, reason="shared data folder not present")


def test_row_layout_and_mirroring_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.uniform(100, 300, size=(21, 2))
    row = landmark_row(points, "my_wave", "ann", "skyhand-record:x", mirrored=False)
    assert row[:5] == ["skyhand-record:x", "ann", "my_wave", "my_wave", "0"] and len(row) == 47
    rel = points - points[0]
    stored = np.array([float(v) for v in row[5:]])
    assert np.allclose(stored.reshape(21, 2), rel / np.abs(rel).max(), atol=1e-4)  # not flipped on disk


def test_bad_label_and_source_are_refused(tmp_path):
    with pytest.raises(RecordError, match="label"):
        record("Open Palm!", str(tmp_path), tmp_path / "out", pipeline=object())
    with pytest.raises(RecordError, match="no images"):
        list(frames_from(str(tmp_path), 1))
    with pytest.raises(RecordError, match="not a camera index"):
        list(frames_from(str(tmp_path / "missing.mp4"), 1))


def test_a_bad_source_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RecordError, match="not a camera index"):
        frames_from(str(tmp_path / "missing.mp4"), 1)  # at the call, not at the first frame
    with pytest.raises(RecordError, match="not a camera index"):
        record("wave", str(tmp_path / "missing.mp4"), out, pipeline=object())
    assert not out.exists()


def test_a_camera_that_is_not_there_is_refused_with_what_to_do(capfd):
    with pytest.raises(RecordError, match=r"cannot open camera 99: no such camera.*video file"):
        frames_from("99", 1)  # no test machine has a hundred cameras
    assert "ERROR" not in capfd.readouterr().err  # OpenCV's own line about the index is kept out


def test_video_frames_are_read_with_a_stride(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for i in range(9):
        writer.write(np.full((48, 64, 3), i * 20, np.uint8))
    writer.release()
    names = [name for name, _, tight in frames_from(str(path), every=3)]
    assert names == ["clip.avi#0", "clip.avi#3", "clip.avi#6"]


@needs_models
@needs_data
def test_recording_a_folder_of_photos_gives_rows_the_readers_accept(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for f in sorted((data_dir() / "photos" / "palm").glob("*.jpg"))[:6]:
        shutil.copy(f, src / f.name)
    summary = record("open_palm", str(src), tmp_path / "out", person="tester", save_frames=True)
    assert summary["frames"] == 6 and summary["samples"] >= 4
    rows = list(csv.DictReader((tmp_path / "out" / "landmarks.csv").open()))
    assert len(rows) == summary["samples"] and {r["group"] for r in rows} == {"tester"}
    assert len(list((tmp_path / "out" / "frames" / "open_palm").glob("*.jpg"))) == summary["samples"]
    parsed = read_landmarks_csv(tmp_path / "out" / "landmarks.csv")
    assert parsed.x.shape == (summary["samples"], 42) and set(parsed.target) == {"open_palm"}
    # a second recording appends, with one header
    record("open_palm", str(src), tmp_path / "out", person="tester", max_samples=1)
    lines = (tmp_path / "out" / "landmarks.csv").read_text().splitlines()
    assert sum(line.startswith("source,") for line in lines) == 1 and len(lines) == summary["samples"] + 2
