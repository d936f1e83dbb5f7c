"""The fault-injection suite: each fault injected while the simulated drone flies, each outcome asserted.

One flight carries most faults in sequence, each followed by its recovery (a fence push, a vision worker killed and
another started, a worker hung and resumed, forged and replayed commands, a flood of malformed messages, a second
commander, and last the commander killed, which lands the drone); a low battery and a lost safety monitor end a
flight each, so they fly their own. Detection thresholds are the failsafe table's (docs/safety.md): the drone must
show the response within ``REACTION_S`` of the fault becoming detectable. Every service not killed must still run at
the end. ``pytest -s`` or the terminal summary prints the table (tests/conftest.py).
"""

from __future__ import annotations

import contextlib
import math
import random
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.drone_agent.executor import ExecutorSettings
from services.safety_monitor.rules import SafetyRules
from shared import auth
from shared.codec import encode
from shared.config import models_dir
from shared.keys import Service, Topic
from shared.messages import Action, FlightState, Frame
from shared.safety import Fault, SafetyLevel
from tests.fault_rig import ROWS, Row, Seen, Stack, flood, forged_land, intruder_bus, put_raw
from tests.waiting import wait_until

pytestmark = [pytest.mark.e2e, pytest.mark.faults, pytest.mark.skipif(
    not (models_dir() / "hand_landmarker.task").is_file(), reason="run `make models` first")]

RULES = SafetyRules()
EXECUTOR = ExecutorSettings()
REACTION_S = 0.2  # the bound: the drone hovers (or lands, returns) within this of the fault being detectable
FENCE_M = 1.2
STACK = ("router", "safety-monitor", "commander", "vision-worker", "drone-agent")


def _scenario(path: Path, steps: list[str], start: str = "{distance_m: 1.5}") -> Path:
    path.write_text("name: faults\nstart: " + start + "\nsteps:\n" + "".join(f"  - {s}\n" for s in steps))
    return path


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """Take off, push against the fence (forward for 6 s, the fence 1.2 m ahead), then forward and back for as long
    as the faults need; the last fault (the commander killed) ends it."""
    out = tmp_path_factory.mktemp("faults")
    moves = ["{gesture: thumbs_up, command: back, distance_m: 0.8, timeout_s: 60}"]
    moves += ["{gesture: victory, command: forward, distance_m: 0.5, timeout_s: 60}",
              "{gesture: thumbs_up, command: back, distance_m: 0.5, timeout_s: 60}"] * 20
    scenario = _scenario(out / "faults.yaml", [
        "{gesture: thumbs_up, command: takeoff, timeout_s: 60}",
        "{gesture: victory, command: hover, hold_s: 6}",  # shows forward: a push into the fence
        *moves, "{gesture: fist, command: land}"])
    stack = Stack(out, scenario, agent_sets=["--set", f"executor.geofence.radius_m={FENCE_M}"])
    try:
        yield stack
    finally:
        stack.close()


def test_a_move_past_the_fence_is_refused_and_the_drone_stays_inside(flight: Stack):
    rec = flight.recorder
    denied = rec.first("ack", 0.0, lambda a: a.result.value == "denied_geofence", 60.0)
    assert denied is not None, flight.log("drone-agent")[-3000:]
    back = rec.first("ack", denied.t, lambda a: a.accepted and a.name == "back", 40.0)
    assert back is not None, "the flight did not go on after the fence"
    farthest = max(math.dist(s.message.position_m[:2], s.message.home_m[:2]) for s in rec.since("telemetry", 0.0))
    # A move is refused when it would end outside; the simulator's wind and a move's braking may still carry the
    # drone a few centimetres on (a drift past the radius is the agent's hover rule), not more.
    assert farthest <= FENCE_M + 0.05
    ROWS.append(Row("a scenario pushing past the fence", None, "move refused (denied_geofence)",
                    f"stayed inside: {farthest:.2f} m of {FENCE_M} m at most; flight went on"))


def test_vision_worker_killed_hovers_at_once_and_resumes_after_restart(flight: Stack):
    rec = flight.recorder
    assert flight.wait_flying(30.0)
    t0 = flight.signal("vision-worker", signal.SIGKILL)
    gone = rec.gone(Service.VISION_WORKER, "worker-1", t0, 5.0)
    assert gone is not None, "the killed worker's token stayed"
    hover = rec.first_override(t0, SafetyLevel.HOVER, Fault.NO_VISION_WORKER, 5.0)
    assert hover is not None, flight.log("safety-monitor")[-3000:]
    assert hover.t - gone <= REACTION_S, f"hover {hover.t - gone:.3f} s after the token went"
    time.sleep(1.0)
    obeyed = [s for s in rec.since("ack", hover.t + 0.1) if s.message.accepted]
    assert obeyed == [], "a command was executed while the drone should hover"
    still = rec.last_telemetry()
    assert still is not None and still.safety_override is SafetyLevel.HOVER
    assert math.hypot(*still.velocity_mps[:2]) < 0.1, still.velocity_mps
    t_restart = time.monotonic()
    flight.service("vision-worker-b", "vision-worker", "worker-1b")
    resumed = rec.accepted_after(t_restart, 30.0)
    assert resumed is not None, flight.log("vision-worker-b")[-3000:]
    ROWS.append(Row("vision worker killed (SIGKILL)", hover.t - t0, "hover (no_vision_worker)",
                    f"hovered; a new worker: flying again {resumed.t - t_restart:.1f} s after its start",
                    key="worker_killed"))


def test_vision_worker_hung_hovers_when_gestures_go_stale_and_resumes(flight: Stack):
    rec = flight.recorder
    assert rec.accepted_after(time.monotonic() - 10.0, 20.0) is not None
    t0 = flight.signal("vision-worker-b", signal.SIGSTOP)
    try:
        hover = rec.first_override(t0, SafetyLevel.HOVER, Fault.GESTURES_STALE, 5.0)
        assert hover is not None, flight.log("safety-monitor")[-3000:]
        last = [s.t for s in rec.since("gesture", t0 - 2.0) if s.t <= t0 + 0.05]
        detectable = (last[-1] if last else t0) + RULES.gesture_stale_s
        assert hover.t - detectable <= REACTION_S, f"hover {hover.t - detectable:.3f} s after gestures went stale"
        time.sleep(1.5)
        assert [s for s in rec.since("ack", hover.t + 0.1) if s.message.accepted] == []
    finally:
        t_cont = flight.signal("vision-worker-b", signal.SIGCONT)
    resumed = rec.accepted_after(t_cont, 20.0)
    assert resumed is not None
    ROWS.append(Row("vision worker hung (SIGSTOP), resumed (SIGCONT)", hover.t - t0, "hover (gestures_stale)",
                    f"hovered; flying again {resumed.t - t_cont:.1f} s after SIGCONT", key="worker_hung"))


def test_forged_and_replayed_commands_are_never_executed(flight: Stack, tmp_path: Path):
    rec = flight.recorder
    assert rec.accepted_after(time.monotonic() - 10.0, 20.0) is not None
    genuine = [s.message for s in rec.since("command", 0.0)]
    assert len(genuine) >= 2
    old, recent = genuine[0], genuine[-1]
    intruder = intruder_bus(flight.endpoint, tmp_path / "other.key")
    t0 = time.monotonic()
    try:
        forged = [
            # Signed, with another key, as the commander and as itself.
            auth.sign(forged_land("commander-1", 10**9), auth.read_key_file(tmp_path / "other.key"), time.time_ns()),
            auth.sign(forged_land("intruder", 7), auth.read_key_file(tmp_path / "other.key"), time.time_ns()),
            forged_land("unsigned-sender", 3),  # no signature at all
        ]
        for message in forged:
            put_raw(intruder, Topic.COMMAND, encode(message))
        # A genuine command altered on the way: the signature no longer matches.
        put_raw(intruder, Topic.COMMAND, encode(recent.model_copy(update={"name": "land", "action": Action.LAND})))
        for message in (recent, old):  # captured genuine commands sent again: within the window and past it
            put_raw(intruder, Topic.COMMAND, encode(message))
        time.sleep(1.5)
    finally:
        intruder.close()
    acks = rec.since("ack", t0)
    foreign = {("commander-1", 10**9), ("intruder", 7), ("unsigned-sender", 3)}
    assert not [a for a in acks if (a.message.command_sender, a.message.command_seq) in foreign]
    for replayed in (recent, old):
        same = [s for s in rec.since("ack", 0.0)
                if (s.message.command_sender, s.message.command_seq) == (replayed.sender, replayed.seq)]
        assert len(same) <= 1, "a replayed command was acknowledged twice"
    assert all(s.message.flight_state is FlightState.FLYING for s in rec.since("telemetry", t0)), \
        "the drone left the air after a forged land"
    log = flight.log("drone-agent")
    for reason in ("forged or altered", "unsigned command", "replayed command", "outside the"):
        assert reason in log, f"the agent did not count a {reason!r} command:\n{log[-3000:]}"
    ROWS.append(Row("forged, altered, unsigned and replayed commands", None, "dropped and counted by the agent",
                    "none acknowledged, no motion"))


def test_a_genuine_command_delayed_past_its_ttl_is_refused(flight: Stack):
    """Signed with the drone's own key, so only its age can stop it: as a command held back on the way would be."""
    rec = flight.recorder
    key = auth.read_key_file(flight.key_file)
    intruder = intruder_bus(flight.endpoint, flight.out / "delay.key")
    ttl_ms = 500
    try:
        late = forged_land("delayed-commander", 1)
        held = time.time_ns() - 2 * ttl_ms * 1_000_000
        late = late.model_copy(update={"stamp_ns": held, "publish_ns": held, "ttl_ms": ttl_ms})
        t0 = time.monotonic()
        put_raw(intruder, Topic.COMMAND, encode(auth.sign(late, key, time.time_ns())))
        ack = rec.first("ack", t0, lambda a: a.command_sender == "delayed-commander", 5.0)
        time.sleep(0.5)
    finally:
        intruder.close()
    assert ack is not None, "the agent did not answer a signed command"
    assert ack.message.result.value == "expired", ack.message
    assert all(s.message.flight_state is FlightState.FLYING for s in rec.since("telemetry", t0))
    ROWS.append(Row(f"a signed land delayed {2 * ttl_ms} ms (ttl {ttl_ms} ms)", ack.t - t0, "refused (expired)",
                    "not executed: the drone flew on", key="late_command"))


def test_frames_corrupted_reordered_delayed_and_duplicated_move_nothing(flight: Stack):
    rec = flight.recorder
    intruder = intruder_bus(flight.endpoint, flight.out / "frames.key")
    genuine: list[Frame] = []
    intruder.subscribe(Topic.CAMERA, Frame, genuine.append)
    t0 = time.monotonic()
    rng = random.Random(1)
    sent = 0
    try:
        assert wait_until(lambda: len(genuine) >= 20, 10.0), "no frames seen"
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            frame = genuine[-1]
            broken = frame.model_copy(update={"jpeg": b"\xff\xd8" + rng.randbytes(200), "landmarks_px": None})
            # Twice again, unreadable, out of order (three frames back) and a second late.
            for bad in (frame, frame, broken, genuine[-4], genuine[-15]):
                put_raw(intruder, Topic.CAMERA, encode(bad))
                sent += 1
            time.sleep(1 / 15)
    finally:
        intruder.close()
    t_end = time.monotonic()
    resumed = rec.accepted_after(t_end, 20.0)
    assert resumed is not None, "the flight did not go on after the bad frames"
    obeyed = {s.message.name for s in rec.since("ack", t0) if s.message.accepted}
    assert obeyed <= {"forward", "back", "hover", "hold"}, obeyed  # what the scenario shows, or a stop
    assert all(flight.running(["router", "safety-monitor", "commander", "vision-worker-b", "drone-agent"]).values())
    assert "does not decode" in flight.log("vision-worker-b"), "the unreadable frames were not said"
    ROWS.append(Row(f"frames duplicated, corrupted, reordered and delayed ({sent} in 3 s)", None,
                    "unreadable and late ones dropped",
                    f"no other command; the flight went on {resumed.t - t_end:.1f} s after"))


def test_a_flood_of_malformed_messages_on_every_key_stops_nothing(flight: Stack, tmp_path: Path):
    rec = flight.recorder
    intruder = intruder_bus(flight.endpoint, tmp_path / "flood.key")
    try:
        sent = flood(intruder, 3.0)
    finally:
        intruder.close()
    t_end = time.monotonic()
    resumed = rec.accepted_after(t_end - 3.0, 20.0)
    assert resumed is not None
    running = flight.running(["router", "safety-monitor", "commander", "vision-worker-b", "drone-agent"])
    assert all(running.values()), running
    assert "not msgpack" in flight.log("drone-agent")
    ROWS.append(Row(f"flood: {sent} malformed messages on every key in 3 s", None, "dropped and counted",
                    "every service kept running; the flight went on"))


def test_a_second_commander_for_the_same_drone_is_refused(flight: Stack):
    second = flight.service("commander-2", "commander", "commander-2")
    with contextlib.suppress(subprocess.TimeoutExpired):
        second.process.wait(10.0)
    code = second.process.poll()
    if code is None:
        flight.launcher.stop(second)
    refused = code is not None and code != 0
    ROWS.append(Row("a second commander for the same drone", None,
                    f"refused at start (exit {code})" if refused else "none: it started",
                    "the first one flew on" if refused else "it ran beside the first"))
    # The first commander's flight must go on either way (the next test kills it and needs it alive).
    assert all(flight.running(["safety-monitor", "commander", "vision-worker-b", "drone-agent"]).values())
    assert refused, f"a second commander for the same drone ran on (exit {code})"


def test_commander_killed_hovers_then_lands_after_its_delay(flight: Stack):
    rec = flight.recorder
    assert rec.accepted_after(time.monotonic() - 10.0, 20.0) is not None
    t0 = flight.signal("commander", signal.SIGKILL)
    gone = rec.gone(Service.COMMANDER, "commander-1", t0, 5.0)
    assert gone is not None
    hover = rec.first_override(t0, SafetyLevel.HOVER, Fault.NO_COMMANDER, 5.0)
    assert hover is not None, flight.log("safety-monitor")[-3000:]
    assert hover.t - gone <= REACTION_S
    land = rec.first_override(t0, SafetyLevel.LAND, Fault.NO_COMMANDER, RULES.service_lost_land_s + 5.0)
    assert land is not None
    assert RULES.service_lost_land_s - 0.5 <= land.t - gone <= RULES.service_lost_land_s + REACTION_S + 0.2
    down = rec.first("telemetry", land.t, lambda t: t.flight_state is FlightState.LANDED, 20.0)
    assert down is not None, "the drone did not land"
    assert all(flight.running(["router", "safety-monitor", "vision-worker-b", "drone-agent"]).values())
    executed = [s.message for s in rec.since("ack", 0.0) if s.message.accepted]
    too_old = [a for a in executed if a.received_ns - a.command_publish_ns > 500_000_000]
    assert executed and too_old == [], f"executed past their ttl: {too_old}"
    ROWS.append(Row("commander killed (SIGKILL)", hover.t - t0, "hover (no_commander), land after "
                    f"{land.t - gone:.1f} s", f"landed {down.t - t0:.1f} s after the kill", key="commander_killed"))


def test_battery_drained_to_the_threshold_lands(tmp_path: Path):
    scenario = _scenario(tmp_path / "battery.yaml", [
        "{gesture: thumbs_up, command: takeoff, timeout_s: 60}",
        "{gesture: open_palm, command: hover, hold_s: 60}", "{gesture: fist, command: land}"])
    # A nearly flat battery that drains fast: the 15 % threshold comes some 5 s after take-off, not 13 minutes.
    threshold = EXECUTOR.land_battery_pct
    with_stack = Stack(tmp_path, scenario, agent_sets=["--set", "sim.battery_start_pct=22",
                                                       "--set", "sim.battery_drain_pct_per_s=1.2"])
    try:
        rec = with_stack.recorder
        up = rec.first("telemetry", 0.0, lambda t: t.flight_state is FlightState.FLYING, 60.0)
        assert up is not None, with_stack.log("drone-agent")[-3000:]
        low = rec.first("telemetry", up.t, lambda t: t.battery_pct <= threshold, 30.0)
        assert low is not None
        failsafe = rec.first("telemetry", up.t, lambda t: t.failsafe is Fault.BATTERY_LOW, 30.0)
        assert failsafe is not None
        assert failsafe.t - low.t <= REACTION_S
        down = rec.first("telemetry", failsafe.t, lambda t: t.flight_state is FlightState.LANDED, 20.0)
        assert down is not None, "the drone did not land on a low battery"
        assert all(with_stack.running(STACK).values())
        ROWS.append(Row(f"battery drained to the threshold ({threshold:g} %)", failsafe.t - low.t,
                        "land (battery_low)", f"landed {down.t - failsafe.t:.1f} s later", key="battery_low"))
    finally:
        with_stack.close()


def _out_and_hold(tmp_path: Path, name: str, forward: str = "distance_m: 0.8") -> tuple[Stack, Seen]:
    """A stack flying take-off, forward (``forward``: the step's options), then a long hover; returns it once the
    forward move was accepted, with that acknowledgement."""
    scenario = _scenario(tmp_path / f"{name}.yaml", [
        "{gesture: thumbs_up, command: takeoff, timeout_s: 60}",
        "{gesture: victory, command: forward, timeout_s: 60, " + forward + "}",
        "{gesture: open_palm, command: hover, hold_s: 60}", "{gesture: fist, command: land}"])
    stack = Stack(tmp_path, scenario)
    try:
        moved = stack.recorder.first("ack", 0.0, lambda a: a.accepted and a.name == "forward", 60.0)
        assert moved is not None, stack.log("drone-agent")[-3000:]
    except BaseException:
        stack.close()
        raise
    return stack, moved


def test_vehicle_telemetry_lost_hovers_refuses_moves_and_flies_on_once_back(tmp_path: Path):
    """The simulated vehicle's reports stop 1.5 s into a 1.6 m forward step, for 2.5 s, while the operator goes on
    showing forward: the drone stops, the commander's further moves are refused, and the move goes on after."""
    lost_for_s = 2.5
    stack, moved = _out_and_hold(tmp_path, "telemetry",
                                 f"distance_m: 1.6, telemetry_lost: {{after_s: 1.5, for_s: {lost_for_s}}}")
    try:
        rec = stack.recorder
        stale = rec.first("telemetry", moved.t, lambda t: t.state_age_s > 0.0, 10.0)
        assert stale is not None, "the vehicle's reports never stopped"
        began = stale.t - stale.message.state_age_s  # as the agent's ticks saw it
        lost = rec.first("telemetry", stale.t, lambda t: t.failsafe is Fault.TELEMETRY_LOST, 5.0)
        assert lost is not None, stack.log("drone-agent")[-3000:]
        detectable = began + EXECUTOR.telemetry_lost_s
        assert lost.t - detectable <= REACTION_S, f"hover {lost.t - detectable:.3f} s after the loss was detectable"
        back = rec.first("telemetry", lost.t, lambda t: t.state_age_s == 0.0 and t.failsafe is None, lost_for_s + 3)
        assert back is not None, "the failsafe did not end with the reports back"
        during = [s.message for s in rec.since("ack", lost.t) if s.t < back.t]
        assert not [a for a in during if a.accepted and a.name not in ("hover", "hold", "land")], during
        refused = [a for a in during if a.fault is Fault.TELEMETRY_LOST]
        resumed = rec.first("ack", back.t, lambda a: a.accepted and a.name == "forward", 20.0)
        assert resumed is not None, "the flight did not go on after the reports came back"
        assert all(stack.running(STACK).values())
        ROWS.append(Row(f"vehicle telemetry lost for {lost_for_s:g} s mid-move", lost.t - began,
                        "hover (telemetry_lost)", f"moves refused while blind: {len(refused)}; flying again "
                        f"{resumed.t - back.t:.1f} s after the reports came back", key="telemetry_lost"))
    finally:
        stack.close()


def test_safety_monitor_killed_returns_home(tmp_path: Path):
    stack, _ = _out_and_hold(tmp_path, "link")
    try:
        rec = stack.recorder
        time.sleep(2.5)
        t0 = stack.signal("safety-monitor", signal.SIGKILL)
        home = rec.first("telemetry", t0, lambda t: t.failsafe is Fault.LINK_LOST, EXECUTOR.link_loss_s + 5.0)
        assert home is not None, stack.log("drone-agent")[-3000:]
        # The last verdict may have been on its way at the kill: the link is lost from its arrival on.
        last_verdict = max((s.t for s in rec.since("safety", 0.0) if s.t <= home.t), default=t0)
        detectable = last_verdict + EXECUTOR.link_loss_s
        assert home.t - detectable <= REACTION_S, f"{home.t - detectable:.3f} s after the link was lost"
        assert home.message.flight_state in (FlightState.RETURNING, FlightState.LANDING)
        down = rec.first("telemetry", home.t, lambda t: t.flight_state is FlightState.LANDED, 30.0)
        assert down is not None, "the drone did not come home and land"
        where = down.message
        assert math.dist(where.position_m[:2], where.home_m[:2]) < 0.5
        assert all(stack.running(["router", "commander", "vision-worker", "drone-agent"]).values())
        ROWS.append(Row("safety monitor killed (SIGKILL)", home.t - t0, "return home (link_lost)",
                        f"landed {math.dist(where.position_m[:2], where.home_m[:2]):.2f} m from home, "
                        f"{down.t - t0:.1f} s after the kill", key="monitor_killed"))
    finally:
        stack.close()



def test_router_killed_and_restarted_the_drone_comes_home_and_every_service_reconnects(tmp_path: Path):
    stack, _ = _out_and_hold(tmp_path, "router")
    try:
        rec = stack.recorder
        time.sleep(2.0)
        t0 = stack.signal("router", signal.SIGKILL)
        time.sleep(1.0)
        stack.launcher.start("router-b", ["router", "--listen", stack.endpoint, "--log-level", "WARNING"])
        back = rec.first("telemetry", t0 + 0.5, lambda t: True, 15.0)
        assert back is not None, "no telemetry after the router came back"
        verdict = rec.first("safety", t0 + 0.5, lambda s: True, 5.0)
        assert verdict is not None, "the safety monitor's verdicts did not come back"
        home = rec.first("telemetry", t0, lambda t: t.failsafe is Fault.LINK_LOST, 2.0)
        if home is not None:  # cut off for longer than link_loss_s: the agent's failsafe
            down = rec.first("telemetry", home.t, lambda t: t.flight_state is FlightState.LANDED, 20.0)
            assert down is not None, "the drone did not come home and land"
            off = math.dist(down.message.position_m[:2], down.message.home_m[:2])
            assert off < 0.5
            action, result = "return home (link_lost)", f"landed {off:.2f} m from home"
        else:  # back within link_loss_s: the flight simply goes on
            assert rec.last_telemetry() is not None and rec.last_telemetry().flight_state is FlightState.FLYING
            action, result = "none needed", "reconnected within the link-loss time; flying on"
        assert all(stack.running(["safety-monitor", "commander", "vision-worker", "drone-agent", "router-b"]).values())
        # While the router is down nobody hears the agent: its response shows only once the recorder is back.
        ROWS.append(Row("router killed (SIGKILL), restarted 1 s later", None, action,
                        f"{result}; every service back {back.t - t0:.1f} s after the kill", key="router_killed"))
    finally:
        stack.close()
