"""Stopping a child process (services/launcher.py): asked first, killed when it does not end in time."""

import select
import signal
import subprocess
import sys
import time

from services.launcher import end_process

# Says it is ready, then ignores SIGTERM: only a kill ends it.
STUBBORN = "import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print('ready', flush=True); " \
           "time.sleep(30)"


def test_a_process_that_ends_when_asked_is_not_killed():
    process = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    started = time.monotonic()
    assert end_process(process, 5.0) == -signal.SIGTERM
    assert time.monotonic() - started < 4.0


def test_a_process_that_ignores_sigterm_is_killed_after_the_timeout():
    process = subprocess.Popen([sys.executable, "-c", STUBBORN], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout is not None and select.select([process.stdout], [], [], 10.0)[0]
        assert process.stdout.readline().strip() == "ready"
        started = time.monotonic()
        assert end_process(process, 0.3) == -signal.SIGKILL
        assert 0.25 <= time.monotonic() - started < 4.0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait(5.0)


def test_a_process_that_has_ended_already_gives_its_status():
    process = subprocess.Popen([sys.executable, "-c", "raise SystemExit(3)"])
    process.wait(10.0)
    assert end_process(process, 5.0) == 3
