"""The one-slot mailbox a frame subscriber and both threaded cameras keep their newest value in (shared/latest.py)."""

import threading
import time

from shared.latest import Latest


def test_the_newest_value_wins_and_is_taken_once():
    slot = Latest[int]()
    assert slot.take(0.0) is None
    for value in (1, 2, 3):
        slot.set(value)
    assert slot.take(0.0) == 3 and slot.overwritten == 2
    assert slot.take(0.0) is None  # once
    slot.set(4)
    assert slot.take(0.0) == 4 and slot.overwritten == 2  # a value taken is not counted as overwritten


def test_wait_new_times_out_without_a_new_value_and_leaves_one_there_for_take():
    slot = Latest[str]()
    started = time.monotonic()
    assert slot.wait_new(0.05) is False
    assert 0.04 <= time.monotonic() - started < 2.0
    slot.set("image")
    assert slot.wait_new(0.0) is True and slot.wait_new(0.0) is True
    assert slot.take(0.0) == "image"
    assert slot.wait_new(0.05) is False
    started = time.monotonic()
    assert slot.take(0.05) is None and time.monotonic() - started >= 0.04


def test_a_reader_waiting_wakes_when_another_thread_sets():
    slot = Latest[int]()
    for wait in (lambda: slot.wait_new(5.0) and slot.take(0.0), lambda: slot.take(5.0)):
        setter = threading.Timer(0.05, slot.set, args=(7,))
        setter.start()
        try:
            started = time.monotonic()
            assert wait() == 7 and time.monotonic() - started < 4.0
        finally:
            setter.cancel()
            setter.join(2.0)
