"""Bounded waiting for the tests that watch something happen on another thread."""

import time
from collections.abc import Callable


def wait_until(condition: Callable[[], bool], timeout_s: float = 5.0, step_s: float = 0.01) -> bool:
    """Whether ``condition`` holds within ``timeout_s`` (asked once more at the end)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step_s)
    return condition()
