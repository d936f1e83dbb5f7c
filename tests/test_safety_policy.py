"""The safety monitor: its rules on what it knows, the one verdict they make, and its wiring over a bus."""

import threading
import time

from services.safety_monitor.main import serve
from services.safety_monitor.policy import SafetyPolicy
from services.safety_monitor.rules import DETECTED, SafetyRules, monitor_rules
from shared.keys import Service, Topic
from shared.memory_bus import MemoryHub
from shared.messages import Gesture, Safety, SafetyLevel, now_ns
from shared.port import QoS
from shared.safety import Fault

RULES = SafetyRules(gesture_stale_s=0.8, low_confidence_s=2.0, confidence_floor=0.5, service_lost_land_s=10.0,
                    startup_grace_s=5.0)
WORKER, COMMANDER = Service.VISION_WORKER, Service.COMMANDER


def healthy(now=0.0):
    p = SafetyPolicy(RULES, started_s=0.0)
    p.on_alive(WORKER, "w1", True, now)
    p.on_alive(COMMANDER, "c1", True, now)
    p.on_gesture("open_palm", 0.9, now)
    return p


def verdict(p: SafetyPolicy, now_s: float) -> Safety:
    return p.verdict(now_s, round(now_s * 1e9))


def test_nominal_when_all_is_well():
    v = verdict(healthy(), 0.5)
    assert v.level is SafetyLevel.NOMINAL and v.fault is None and v.reason == "all clear"
    assert healthy().evaluate(0.5) is None


def test_stale_gestures_hover():
    p = healthy()
    v = verdict(p, 1.0)
    assert v.level is SafetyLevel.HOVER and v.fault is Fault.GESTURES_STALE and "stale" in v.reason


def test_low_confidence_for_a_while_hovers():
    p = healthy()
    for i in range(25):
        p.on_gesture("fist", 0.3, 0.1 * i)
    assert verdict(p, 1.5).level is SafetyLevel.NOMINAL
    p.on_gesture("fist", 0.3, 2.1)
    v = verdict(p, 2.1)
    assert v.level is SafetyLevel.HOVER and v.fault is Fault.LOW_CONFIDENCE and "low confidence" in v.reason
    p.on_gesture("none", 0.0, 2.2)  # no hand is a confident "nothing", not an unsure gesture
    assert verdict(p, 2.2).level is SafetyLevel.NOMINAL


def test_lost_worker_hovers_then_lands_then_recovers():
    p = healthy()
    p.on_alive(WORKER, "w1", False, 1.0)
    for t in (1.0, 5.0, 10.9):
        p.on_gesture("none", 0.0, t)  # even with gestures still arriving from a stale queue
        v = verdict(p, t)
        assert v.level is SafetyLevel.HOVER and v.fault is Fault.NO_VISION_WORKER
    p.on_gesture("none", 0.0, 11.0)
    v = verdict(p, 11.0)
    assert v.level is SafetyLevel.LAND and v.fault is Fault.NO_VISION_WORKER and "vision-worker" in v.reason
    p.on_alive(WORKER, "w2", True, 12.0)
    p.on_gesture("none", 0.0, 12.0)
    assert verdict(p, 12.0).level is SafetyLevel.NOMINAL


def test_lost_commander_is_its_own_fault():
    p = healthy()
    p.on_alive(COMMANDER, "c1", False, 1.0)
    p.on_gesture("none", 0.0, 1.5)
    v = verdict(p, 1.5)
    assert v.level is SafetyLevel.HOVER and v.fault is Fault.NO_COMMANDER and v.reason == "no commander alive (0.5 s)"


def test_one_of_two_workers_lost_is_fine():
    p = healthy()
    p.on_alive(WORKER, "w2", True, 0.0)
    p.on_alive(WORKER, "w1", False, 0.1)
    p.on_gesture("fist", 0.9, 0.2)
    assert verdict(p, 0.2).level is SafetyLevel.NOMINAL


def test_startup_grace_then_missing_services_count():
    p = SafetyPolicy(RULES, started_s=0.0)
    assert verdict(p, 4.0).level is SafetyLevel.NOMINAL
    v = verdict(p, 6.0)
    assert v.level is SafetyLevel.HOVER
    # Both services and the gestures are missing: the first rule (the vision worker's) gives the reason.
    assert v.fault is Fault.NO_VISION_WORKER and v.reason == "no vision-worker alive (6.0 s)"
    assert verdict(p, 10.5).level is SafetyLevel.LAND


def test_the_verdict_says_since_when_its_level_holds():
    p = SafetyPolicy(RULES, started_s=0.0, started_ns=7)
    assert verdict(p, 1.0).since_ns == 7
    assert verdict(p, 6.0).since_ns == 6_000_000_000  # hover from here
    assert verdict(p, 7.0).since_ns == 6_000_000_000  # still the same hover
    assert verdict(p, 10.0).since_ns == 10_000_000_000  # land


def test_the_rules_cover_what_the_monitor_detects():
    assert {rule.fault for rule in monitor_rules(SafetyRules())} == DETECTED


def test_serve_over_a_bus_reports_a_worker_gone_as_its_fault():
    hub = MemoryHub()
    rules = SafetyRules(startup_grace_s=0.0, gesture_stale_s=5.0)
    policy = SafetyPolicy(rules, started_s=time.monotonic(), started_ns=now_ns())
    monitor = hub.bus("sky1", Service.SAFETY_MONITOR, "safety-1")
    worker = hub.bus("sky1", WORKER, "worker-1")
    hub.bus("sky1", COMMANDER, "commander-1")
    stop = threading.Event()
    thread = threading.Thread(target=serve, args=(monitor, policy, stop, 0.02), daemon=True)
    thread.start()
    try:
        gestures = worker.publisher(Topic.GESTURE, QoS.STATE)
        gestures.put(Gesture(stamp_ns=now_ns(), frame_seq=0, gesture="open_palm", score=0.9, frame_publish_ns=1,
                             received_ns=1, publish_ns=1, worker="worker-1"))
        deadline = time.monotonic() + 5.0
        while not hub.messages(Safety) and time.monotonic() < deadline:
            time.sleep(0.01)
        first = hub.messages(Safety)[0]
        assert first.level is SafetyLevel.NOMINAL and first.drone == "sky1" and first.sender == "safety-1"
        worker.close()  # its liveliness token goes
        while time.monotonic() < deadline and not any(s.fault is Fault.NO_VISION_WORKER for s in hub.messages(Safety)):
            time.sleep(0.01)
        lost = [s for s in hub.messages(Safety) if s.fault is Fault.NO_VISION_WORKER]
        assert lost, hub.messages(Safety)[-3:]
        assert lost[0].level is SafetyLevel.HOVER and "no vision-worker alive" in lost[0].reason
    finally:
        stop.set()
        thread.join(5)
    assert not thread.is_alive()


def test_a_change_of_verdict_is_published_at_once_not_at_the_next_heartbeat():
    """A heartbeat of 2 s: a worker's token going must still reach the bus within a few checks."""
    hub = MemoryHub()
    rules = SafetyRules(startup_grace_s=0.0, gesture_stale_s=30.0)
    policy = SafetyPolicy(rules, started_s=time.monotonic(), started_ns=now_ns())
    monitor = hub.bus("sky1", Service.SAFETY_MONITOR, "safety-1")
    worker = hub.bus("sky1", WORKER, "worker-1")
    hub.bus("sky1", COMMANDER, "commander-1")
    stop = threading.Event()
    thread = threading.Thread(target=serve, args=(monitor, policy, stop, 2.0, 0.02), daemon=True)
    thread.start()
    try:
        worker.publisher(Topic.GESTURE, QoS.STATE).put(Gesture(
            stamp_ns=now_ns(), frame_seq=0, gesture="open_palm", score=0.9, frame_publish_ns=1, received_ns=1,
            publish_ns=1, worker="worker-1"))
        deadline = time.monotonic() + 5.0
        while not hub.messages(Safety) and time.monotonic() < deadline:
            time.sleep(0.005)
        assert hub.messages(Safety) and hub.messages(Safety)[0].level is SafetyLevel.NOMINAL
        t0 = time.monotonic()
        worker.close()
        while time.monotonic() < deadline and not any(s.fault is Fault.NO_VISION_WORKER for s in hub.messages(Safety)):
            time.sleep(0.005)
        took = time.monotonic() - t0
        assert any(s.fault is Fault.NO_VISION_WORKER for s in hub.messages(Safety)), hub.messages(Safety)[-3:]
        assert took < 0.5, f"the change waited {took:.2f} s for the heartbeat"
        # Nothing changes after: no verdict until the heartbeat, not one per check.
        count = len(hub.messages(Safety))
        time.sleep(0.3)
        assert len(hub.messages(Safety)) == count
    finally:
        stop.set()
        thread.join(5)
    assert not thread.is_alive()
