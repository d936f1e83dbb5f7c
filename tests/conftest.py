"""Fixtures shared by the tests that need a Zenoh router, and the fuzz tests' hypothesis profile."""

import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from services.launcher import free_port
from shared.bus import run_router

# The fuzz tests (tests/test_fuzz_*.py) run 200 examples each by default, so together they stay within a minute;
# SKYHAND_FUZZ_EXAMPLES=20000 makes a long run. No deadline: a 2-core machine shared with other work is slow at times.
settings.register_profile(
    "skyhand", max_examples=int(os.environ.get("SKYHAND_FUZZ_EXAMPLES", "200")), deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile("skyhand")


@pytest.fixture()
def router() -> Iterator[str]:
    """A Zenoh router on a free loopback port, in this process; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    thread = threading.Thread(target=run_router, args=([endpoint], stop), daemon=True)
    thread.start()
    time.sleep(0.3)
    yield endpoint
    stop.set()
    thread.join(5)


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """The fault-injection suite's table (tests/test_faults.py), when it ran."""
    from tests.fault_rig import ROWS, save, table

    if ROWS:
        terminalreporter.write_sep("=", "fault injection: fault, time to detect, action, result")
        terminalreporter.write_line(table(ROWS))
        if os.environ.get("SKYHAND_FAULTS_JSON"):  # bench/faults.py reads them there
            save(ROWS, Path(os.environ["SKYHAND_FAULTS_JSON"]))
