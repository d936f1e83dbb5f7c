"""MediaPipe's native start-up notices are dropped from stderr; everything else written there is kept."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from services.vision_worker import native_log
from shared.config import REPO_ROOT

NOTICES = (
    "INFO: [environment.cc:36] Creating LiteRT environment with options\n",
    "INFO: [accelerator_registry.cc:54] RegisterAccelerator: ptr=0x7f89b8003100, name=CpuAccelerator\n",
    "INFO: [accelerator_registry.cc:43] DestroyAccelerator: ptr=0x7f89b8003100, name=CpuAccelerator\n",
    "INFO: [cpu_registry.cc:75] XNNPACK CPU accelerator registered.\n",
    "INFO: [compiled_model.cc:1022] Flatbuffer model initialized directly from incoming litert model.\n",
    "INFO: Created TensorFlow Lite XNNPACK delegate for CPU.\n",
    "WARNING: [model_load.cc:402] Sparsity tensors may not yet be fully supported.\n",
    "WARNING: Read-only tensor #3 (model_1/model/up_sampling2d_1/mul) has an unaligned buffer (0x7f89cfa2a1c2, "
    "required alignment 4); copying to an aligned heap buffer. Re-export the model to align buffers\n",
)
REAL = (
    "E0000 00:00:1797908042.866491 9447 calculator_graph.cc:928] INTERNAL: model file is corrupt\n",
    "WARNING: [model_load.cc:88] Failed to open model file\n",
    "INFO: something a user wrote\n",
    "skyhand INFO 98 frames processed\n",
)


def test_only_the_known_notices_are_dropped() -> None:
    assert all(native_log.is_notice(line) for line in NOTICES)
    assert not any(native_log.is_notice(line) for line in REAL)
    mixed = NOTICES[0] + REAL[0] + NOTICES[6] * 3 + REAL[1]
    assert native_log.kept_lines(mixed) == REAL[0] + REAL[1]


def test_native_writes_in_the_block_lose_the_notices_and_keep_the_rest_in_order(
        capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(native_log.SHOW_ALL_ENV, raising=False)
    with native_log.quiet_notices():
        os.write(2, NOTICES[0].encode())
        os.write(2, REAL[0].encode())
        with native_log.quiet_notices():  # re-entrant: a model made while another is made
            os.write(2, NOTICES[6].encode())
        os.write(2, REAL[1].encode())
    os.write(2, b"after the block\n")
    assert capfd.readouterr().err == REAL[0] + REAL[1] + "after the block\n"


def test_an_error_raised_in_the_block_still_restores_stderr_and_shows_what_was_written(
        capfd: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(native_log.SHOW_ALL_ENV, raising=False)
    with pytest.raises(RuntimeError), native_log.quiet_notices():
        os.write(2, REAL[0].encode())
        raise RuntimeError("model failed")
    os.write(2, b"stderr is back\n")
    assert capfd.readouterr().err == REAL[0] + "stderr is back\n"


def test_a_process_without_stderr_still_makes_its_models(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(native_log.SHOW_ALL_ENV, raising=False)

    def no_stderr(fd: int) -> int:
        raise OSError(9, "Bad file descriptor")

    monkeypatch.setattr(native_log.os, "dup", no_stderr)
    ran = 0
    with native_log.quiet_notices():
        ran += 1
    monkeypatch.setattr(native_log.sys, "stderr", None)  # what Python sets when started with 2>&-
    with native_log.quiet_notices():
        ran += 1
    assert ran == 2


def test_the_environment_setting_keeps_every_line(capfd: pytest.CaptureFixture[str],
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(native_log.SHOW_ALL_ENV, "all")
    with native_log.quiet_notices():
        os.write(2, NOTICES[0].encode())
    assert capfd.readouterr().err == NOTICES[0]


@pytest.mark.skipif(not (REPO_ROOT / "models" / "pose_landmarker_full.task").is_file(),
                    reason="models missing: run `make models`")
def test_making_and_closing_the_pose_model_writes_no_notice(capfd: pytest.CaptureFixture[str],
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(native_log.SHOW_ALL_ENV, raising=False)
    from services.vision_worker.person import PoseLocator

    PoseLocator().close()
    err = capfd.readouterr().err
    assert "Sparsity tensors" not in err
    assert "LiteRT environment" not in err


@pytest.mark.skipif(not (REPO_ROOT / "models" / "hand_landmarker.task").is_file(),
                    reason="models missing: run `make models`")
def test_a_vision_worker_stopped_before_it_found_a_router_logs_its_own_lines_only() -> None:
    from services.launcher import free_port

    env = {k: v for k, v in os.environ.items() if k != native_log.SHOW_ALL_ENV}
    worker = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "run", "vision-worker", "--connect", f"tcp/127.0.0.1:{free_port()}",
         "--set", "pipeline=long-range-appearance"],  # the pipeline with the most models: hands and pose
        cwd=REPO_ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        assert worker.stdout is not None
        first = worker.stdout.readline()  # "starting vision-worker …", written before the models are made
        assert "starting vision-worker" in first
        time.sleep(min(4.0, max(0.0, deadline - time.monotonic())))  # the models are made, the router awaited
        worker.send_signal(signal.SIGTERM)
        rest, _ = worker.communicate(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        if worker.poll() is None:
            worker.kill()
            worker.wait(10)
    assert "stopped while waiting for a Zenoh router" in rest
    assert not [line for line in rest.splitlines() if native_log.is_notice(line)], rest
