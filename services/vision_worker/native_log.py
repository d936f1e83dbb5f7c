"""Keeps MediaPipe's native start-up and shutdown chatter out of the worker's log.

Why: every MediaPipe model made or closed writes lines such as `INFO: [environment.cc:36] Creating LiteRT
environment` and, for the pose model, `Sparsity tensors may not yet be fully supported` three dozen times, straight
to file descriptor 2 from C++; no environment variable of the wheel turns them off. A vision worker's log held about
six of those lines for each of its own (52 of 61 in a demo flight). While a model is made or closed, descriptor 2
is pointed at a temporary file; the lines that match a known notice are dropped and every other line (a real error
included) is written to the real stderr afterwards, in order. `SKYHAND_NATIVE_LOG=all` keeps everything.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager

SHOW_ALL_ENV = "SKYHAND_NATIVE_LOG"

# Notices of LiteRT and MediaPipe seen when a model is made or closed; each says nothing a user can act on.
NOTICE = re.compile(
    r"^(?:INFO: \[(?:environment|accelerator_registry|cpu_registry|compiled_model)\.cc:\d+\]"
    r"|INFO: Created TensorFlow Lite XNNPACK delegate"
    r"|WARNING: \[model_load\.cc:\d+\] Sparsity tensors"
    r"|WARNING: Read-only tensor #\d+ .* has an unaligned buffer)")

_lock = threading.RLock()
_capturing = False  # descriptor 2 already points at a capture: an inner block leaves it there


def is_notice(line: str) -> bool:
    """Whether a line of native output is one of the known start-up or shutdown notices."""
    return NOTICE.match(line) is not None


def kept_lines(text: str) -> str:
    """`text` without its notice lines."""
    return "".join(line for line in text.splitlines(keepends=True) if not is_notice(line))


def _dup_stderr() -> int | None:
    """A copy of descriptor 2, or None where the process has no stderr."""
    if sys.stderr is None:
        return None
    try:
        return os.dup(2)
    except OSError:
        return None


@contextmanager
def quiet_notices() -> Iterator[None]:
    """Within the block, native writes to stderr lose their known notices; everything else is kept.

    Re-entrant, and one block at a time in the process (descriptor 2 is the process's, not the thread's): another
    thread's log lines written meanwhile come out when the block ends."""
    global _capturing
    if os.environ.get(SHOW_ALL_ENV, "").lower() == "all":
        yield
        return
    with _lock:
        if _capturing:
            yield
            return
        saved = _dup_stderr()
        if saved is None:  # started with stderr closed: nothing to keep clean
            yield
            return
        sys.stderr.flush()
        with tempfile.TemporaryFile() as capture:
            os.dup2(capture.fileno(), 2)
            _capturing = True
            try:
                yield
            finally:
                _capturing = False
                sys.stderr.flush()
                os.dup2(saved, 2)
                os.close(saved)
                capture.seek(0)
                rest = kept_lines(capture.read().decode("utf-8", errors="replace"))
                if rest:
                    sys.stderr.write(rest)
                    sys.stderr.flush()
