"""The MAVLink backend against the emulator's PX4 and ArduPilot personalities on free 127.0.0.1 ports: it connects,
takes off, flies velocity setpoints the right way in the world frame, returns and lands; and every failure comes
back typed (denied arming, a refused mode, no COMMAND_ACK, lost heartbeat, offboard lost, garbled input)."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from mavlink_rig import emulator, unknown_message
from waiting import wait_until

from services.drone_agent.mavlink.backend import MavlinkConfig, MavlinkVehicle, create
from services.drone_agent.mavlink.modes import Autopilot
from services.drone_agent.vehicle import Action, ActionResult, BodyVelocity, FlightState, Vehicle
from services.emulators.mavlink import MavlinkEmulator

PX4, APM = Autopilot.PX4, Autopilot.ARDUPILOT


@contextmanager
def backend(emu: MavlinkEmulator, tcp: bool = False, **changes) -> Iterator[MavlinkVehicle]:
    endpoint = (f"tcp:127.0.0.1:{emu.tcp_address[1]}" if tcp and emu.tcp_address
                else f"udpin:127.0.0.1:{emu.udp_ports[0]}")
    home = emu.world.vehicle.state().home_m
    vehicle = create(MavlinkConfig(endpoint=endpoint, home_m=home, **changes), 10.0)
    vehicle.connect()
    try:
        yield vehicle
    finally:
        vehicle.close()


def fly_to_flying(vehicle: MavlinkVehicle) -> None:
    assert vehicle.takeoff() is ActionResult.ACCEPTED
    assert wait_until(lambda: vehicle.state().flight_state is FlightState.FLYING, 10.0), vehicle.state()


def hold_velocity(vehicle: MavlinkVehicle, setpoint: BodyVelocity, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        assert vehicle.set_body_velocity(setpoint) == setpoint
        time.sleep(0.2)


def truth(emu: MavlinkEmulator) -> tuple[float, float, float]:
    return emu.world.vehicle.state().position_m


def test_px4_takes_off_flies_offboard_the_right_way_and_lands():
    with emulator(PX4) as emu, backend(emu) as vehicle:
        assert isinstance(vehicle, Vehicle) and vehicle.is_connected
        start = vehicle.state()
        assert start.flight_state is FlightState.LANDED
        assert math.dist(start.position_m, truth(emu)) < 0.05 and start.yaw_rad == pytest.approx(-math.pi)
        assert vehicle.set_body_velocity(BodyVelocity(forward=0.5)) == BodyVelocity()  # landed: never sent
        fly_to_flying(vehicle)
        assert emu.autopilot.mode == "AUTO.LOITER"
        before = truth(emu)
        hold_velocity(vehicle, BodyVelocity(forward=0.5), 1.6)  # forward faces the operator: world -x
        after = truth(emu)
        assert emu.autopilot.mode == "OFFBOARD"
        assert after[0] - before[0] < -0.4 and abs(after[1] - before[1]) < 0.25, (before, after)
        assert math.dist(vehicle.state().position_m, after) < 0.15
        hold_velocity(vehicle, BodyVelocity(left=0.5), 1.2)  # the drone's left is the operator's right: -y
        assert truth(emu)[1] - after[1] < -0.3
        assert vehicle.hover() is ActionResult.ACCEPTED
        assert vehicle.land() is ActionResult.ACCEPTED
        assert wait_until(lambda: not emu.autopilot.armed, 10.0)
        assert vehicle.state().flight_state is FlightState.LANDED and truth(emu)[2] == 0.0
        assert vehicle.land() is ActionResult.DENIED_LANDED
        assert vehicle.outcomes() == []


def test_ardupilot_over_tcp_flies_guided_returns_home_and_disarms():
    with emulator(APM, tcp=True) as emu, backend(emu, tcp=True) as vehicle:
        home = vehicle.state().home_m
        fly_to_flying(vehicle)
        assert emu.autopilot.mode == "GUIDED" and vehicle.takeoff() is ActionResult.DENIED_NOT_LANDED
        before = truth(emu)
        hold_velocity(vehicle, BodyVelocity(forward=0.5, up=0.3), 1.6)
        after = truth(emu)
        assert after[0] - before[0] < -0.4 and after[2] - before[2] > 0.2, (before, after)
        assert vehicle.return_home() is ActionResult.ACCEPTED
        assert wait_until(lambda: vehicle.state().flight_state is FlightState.RETURNING, 3.0)
        assert emu.autopilot.mode == "RTL"
        refused = vehicle.hover()  # GUIDED to hold: the emulator cannot leave RTL in flight, and says so
        assert refused is ActionResult.FAILED
        assert wait_until(lambda: not emu.autopilot.armed, 15.0)
        # The disarm reaches the backend with the next heartbeat (1 Hz), not at once.
        assert wait_until(lambda: vehicle.state().flight_state is FlightState.LANDED, 2.0), vehicle.state()
        assert math.dist(vehicle.state().position_m[:2], home[:2]) < 0.3
        assert vehicle.outcomes() == []  # the refused GUIDED was the hover's answer, not a failsafe later


@pytest.mark.parametrize("autopilot", [PX4, APM])
def test_disarm_is_refused_in_the_air_but_an_emergency_stop_is_not(autopilot):
    with emulator(autopilot) as emu, backend(emu) as vehicle:
        fly_to_flying(vehicle)
        assert vehicle.disarm() is ActionResult.DENIED_STATE and emu.autopilot.armed  # never sent in the air
        assert vehicle.emergency() is ActionResult.ACCEPTED
        assert wait_until(lambda: not emu.autopilot.armed, 2.0)


@pytest.mark.parametrize(("autopilot", "expected"), [(PX4, ActionResult.DENIED_STATE), (APM, ActionResult.FAILED)])
def test_arming_before_the_estimator_is_ready_is_refused(autopilot, expected):
    with emulator(autopilot, ready_after_s=30.0) as emu, backend(emu) as vehicle:
        assert vehicle.takeoff() is expected
        assert not emu.autopilot.armed and vehicle.outcomes() == []


@pytest.mark.parametrize("autopilot", [PX4, APM])
def test_arming_with_a_low_battery_is_denied_battery(autopilot):
    with emulator(autopilot, battery_pct=12.0) as emu, backend(emu, low_battery_pct=10.0) as vehicle:
        assert vehicle.state().battery_pct == pytest.approx(12.0, abs=1.0)
        assert vehicle.takeoff() is ActionResult.DENIED_BATTERY  # from the autopilot's STATUSTEXT
        assert not emu.autopilot.armed


def test_no_command_ack_in_time_is_a_late_timeout():
    with emulator(PX4) as emu, backend(emu, reply_timeout_s=0.8, action_wait_s=0.2) as vehicle:
        emu.unanswered_commands.add(400)  # MAV_CMD_COMPONENT_ARM_DISARM
        assert vehicle.takeoff() is ActionResult.ACCEPTED  # still waiting when the call returns
        assert wait_until(lambda: bool(vehicle._outcomes), 3.0)
        [outcome] = vehicle.outcomes()
        assert outcome.action is Action.TAKEOFF and outcome.result is ActionResult.TIMEOUT
        assert "arm: no COMMAND_ACK" in outcome.reason and vehicle.outcomes() == []


def test_offboard_lost_lands_the_px4_and_the_move_ends_denied_failsafe():
    with emulator(PX4) as emu, backend(emu) as vehicle:
        fly_to_flying(vehicle)
        hold_velocity(vehicle, BodyVelocity(left=0.3), 0.6)
        assert emu.autopilot.mode == "OFFBOARD"
        vehicle._send_velocity = lambda ned, yaw_rate: None  # type: ignore[method-assign]  # the stream dies
        assert wait_until(lambda: emu.autopilot.mode == "AUTO.LAND", 3.0)
        assert wait_until(lambda: bool(vehicle._outcomes), 3.0)
        [outcome] = vehicle.outcomes()
        assert outcome.action is Action.MOVE and outcome.result is ActionResult.DENIED_FAILSAFE
        assert "OFFBOARD for AUTO.LAND" in outcome.reason and "offboard" in outcome.reason
        assert wait_until(lambda: vehicle.state().flight_state is FlightState.LANDED, 8.0)


def test_a_lost_heartbeat_disconnects_until_it_is_back(caplog):
    caplog.set_level(logging.INFO, "skyhand.mavlink")
    with emulator(APM) as emu, backend(emu, heartbeat_timeout_s=0.5) as vehicle:
        vehicle.poll(0.0)
        emu.muted.set()
        assert wait_until(lambda: not vehicle.is_connected, 3.0)
        vehicle.poll(1.0)
        assert "disconnected" in caplog.text
        assert vehicle.takeoff() is ActionResult.NOT_CONNECTED
        assert vehicle.set_body_velocity(BodyVelocity(forward=0.3)) == BodyVelocity()
        emu.muted.clear()
        assert wait_until(lambda: vehicle.is_connected, 3.0)
        vehicle.poll(2.0)
        assert caplog.text.count("connected") >= 2


def test_garbled_and_unknown_messages_are_logged_once_and_the_backend_goes_on(caplog):
    caplog.set_level(logging.WARNING, "skyhand.mavlink")
    with emulator(PX4) as emu, backend(emu) as vehicle:
        good = emu.wire.heartbeat().pack(emu.wire.enc)
        bad_crc = bytes(good[:-1]) + bytes([good[-1] ^ 0xFF])
        for _ in range(3):
            emu.send_raw(unknown_message())
            emu.send_raw(bad_crc)
            emu.send_raw(b"\xfe\x05garbage")
        assert wait_until(lambda: "unknown MAVLink message id 42424" in caplog.text, 3.0), caplog.text
        assert wait_until(lambda: "bad MAVLink data" in caplog.text, 3.0), caplog.text
        beat = vehicle.view.heartbeat_s
        assert wait_until(lambda: vehicle.view.heartbeat_s != beat, 3.0) and vehicle.is_connected
        assert caplog.text.count("unknown MAVLink message id 42424") == 1
        assert vehicle.takeoff() is ActionResult.ACCEPTED
