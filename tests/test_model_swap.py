"""Hot model swap: an offered model is checked and swapped into a running worker, a bad one refused."""

import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.launcher import Launcher, free_port, wait_for_port
from services.vision_worker.classifier import ModelError
from services.vision_worker.model_swap import load_offered, offer_from_files
from shared.config import models_dir
from shared.messages import ModelUpdate

ROOT = Path(__file__).resolve().parent.parent
MODEL = models_dir() / "gesture_classifier.onnx"
LABELS = models_dir() / "gesture_labels.json"


def offer(onnx: bytes, labels: list[str], sha: str | None = None) -> ModelUpdate:
    return ModelUpdate(drone="sky1", seq=0, stamp_ns=1, onnx=onnx, labels=labels,
                       sha256=sha or hashlib.sha256(onnx).hexdigest())


def test_good_model_loads(tmp_path):
    update = offer_from_files(MODEL, None, 1)
    classifier = load_offered(update, keep_dir=tmp_path)
    assert classifier.sha256 == update.sha256
    assert classifier.labels == json.loads(LABELS.read_text())


def test_checksum_mismatch_is_refused(tmp_path):
    data = MODEL.read_bytes()
    with pytest.raises(ModelError, match="checksum mismatch"):
        load_offered(offer(data, json.loads(LABELS.read_text()), sha="0" * 64), keep_dir=tmp_path)


def test_garbage_and_wrong_labels_are_refused(tmp_path):
    with pytest.raises(ModelError):
        load_offered(offer(b"definitely not onnx", ["a", "b"]), keep_dir=tmp_path)
    with pytest.raises(ModelError):
        load_offered(offer(MODEL.read_bytes(), ["only", "two"]), keep_dir=tmp_path)


def test_a_refused_model_leaves_no_files_behind(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(ModelError):
        load_offered(offer(b"definitely not onnx", ["a", "b"]))  # no cache folder: a temporary one
    assert list(tmp_path.iterdir()) == []
    cache = tmp_path / "cache"
    with pytest.raises(ModelError):
        load_offered(offer(b"not onnx either", ["a", "b"]), keep_dir=cache)
    assert list(cache.iterdir()) == []
    good = load_offered(offer_from_files(MODEL, None, 1), keep_dir=cache)
    assert good.model_path.is_file()  # an accepted model stays where the worker loads it from


@pytest.mark.skipif(not (models_dir() / "hand_landmarker.task").is_file(), reason="run `make models` first")
def test_running_worker_swaps_a_good_model_and_keeps_it_on_a_bad_one(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bad = tmp_path / "bad" / "gesture_classifier.onnx"
    bad.parent.mkdir()
    bad.write_bytes(MODEL.read_bytes()[: len(MODEL.read_bytes()) // 2])
    (bad.parent / "gesture_labels.json").write_text(LABELS.read_text())

    def push(path: Path) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "services.cli", "model", "push", str(path), "--connect",
                               endpoint, "--wait", "10"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                              env={**os.environ})

    with Launcher(log_dir=tmp_path / "logs") as launcher:
        launcher.start("router", ["router", "--listen", endpoint])
        assert wait_for_port("127.0.0.1", port, 15)
        launcher.start("worker", ["run", "vision-worker", "--connect", endpoint, "--instance", "w1"])
        deadline = time.monotonic() + 60
        good = push(MODEL)
        while "no vision worker alive" in good.stderr and time.monotonic() < deadline:
            time.sleep(1)
            good = push(MODEL)
        assert good.returncode == 0, good.stdout + good.stderr
        assert f"w1: now uses {hashlib.sha256(MODEL.read_bytes()).hexdigest()[:12]}" in good.stdout
        refused = push(bad)
        assert refused.returncode == 1
        assert "REFUSED" in refused.stdout and "still uses" in refused.stdout
