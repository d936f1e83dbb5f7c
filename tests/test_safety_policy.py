from services.safety_monitor.policy import SafetyPolicy, SafetyRules
from shared.messages import SafetyLevel

RULES = SafetyRules(gesture_stale_s=0.8, low_confidence_s=2.0, confidence_floor=0.5, service_lost_land_s=10.0,
                    startup_grace_s=5.0)


def healthy(now=0.0):
    p = SafetyPolicy(RULES, started_s=0.0)
    p.on_alive("vision-worker", "w1", True, now)
    p.on_alive("commander", "c1", True, now)
    p.on_gesture("open_palm", 0.9, now)
    return p


def test_nominal_when_all_is_well():
    assert healthy().evaluate(0.5).level is SafetyLevel.NOMINAL


def test_stale_gestures_hover():
    p = healthy()
    v = p.evaluate(1.0)
    assert v.level is SafetyLevel.HOVER and "stale" in v.reason


def test_low_confidence_for_a_while_hovers():
    p = healthy()
    for i in range(25):
        p.on_gesture("fist", 0.3, 0.1 * i)
    assert p.evaluate(1.5).level is SafetyLevel.NOMINAL
    p.on_gesture("fist", 0.3, 2.1)
    v = p.evaluate(2.1)
    assert v.level is SafetyLevel.HOVER and "low confidence" in v.reason
    p.on_gesture("none", 0.0, 2.2)  # no hand is a confident "nothing", not an unsure gesture
    assert p.evaluate(2.2).level is SafetyLevel.NOMINAL


def test_lost_worker_hovers_then_lands_then_recovers():
    p = healthy()
    p.on_alive("vision-worker", "w1", False, 1.0)
    for t in (1.0, 5.0, 10.9):
        p.on_gesture("none", 0.0, t)  # even with gestures still arriving from a stale queue
        assert p.evaluate(t).level is SafetyLevel.HOVER
    p.on_gesture("none", 0.0, 11.0)
    v = p.evaluate(11.0)
    assert v.level is SafetyLevel.LAND and "vision-worker" in v.reason
    p.on_alive("vision-worker", "w2", True, 12.0)
    p.on_gesture("none", 0.0, 12.0)
    assert p.evaluate(12.0).level is SafetyLevel.NOMINAL


def test_one_of_two_workers_lost_is_fine():
    p = healthy()
    p.on_alive("vision-worker", "w2", True, 0.0)
    p.on_alive("vision-worker", "w1", False, 0.1)
    p.on_gesture("fist", 0.9, 0.2)
    assert p.evaluate(0.2).level is SafetyLevel.NOMINAL


def test_startup_grace_then_missing_services_count():
    p = SafetyPolicy(RULES, started_s=0.0)
    assert p.evaluate(4.0).level is SafetyLevel.NOMINAL
    v = p.evaluate(6.0)
    assert v.level is SafetyLevel.HOVER
    assert p.evaluate(10.5).level is SafetyLevel.LAND
