"""The pure parts of the MAVLink backend and emulator: modes both ways, command sequences, COMMAND_ACK results,
flight states, frames, the vehicle view fed by hand-made messages, and the emulated autopilot's rules on a fake
clock."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from services.drone_agent.mavlink import sequences as seq
from services.drone_agent.mavlink.modes import (
    ARDUCOPTER_MODES,
    PX4_AUTO_SUB_MODES,
    Autopilot,
    UnknownMode,
    autopilot_of,
    decode_mode,
    decode_set_mode,
    encode_mode,
    heartbeat_custom_mode,
)
from services.drone_agent.mavlink.view import VehicleView
from services.drone_agent.sim.physics import SimVehicleConfig
from services.drone_agent.sim.vehicle import SimVehicle
from services.emulators.mavlink_autopilot import AutopilotConfig, EmulatedAutopilot
from shared.messages import ActionResult, FlightState

PX4, APM = Autopilot.PX4, Autopilot.ARDUPILOT


def test_arducopter_modes_are_numbers_both_ways():
    for name, number in ARDUCOPTER_MODES.items():
        assert encode_mode(APM, name) == (number, 0)
        assert heartbeat_custom_mode(APM, name) == number
        assert decode_mode(APM, number) == name
    assert encode_mode(APM, "guided") == (4, 0) and decode_mode(APM, 4) == "GUIDED"
    assert decode_mode(APM, 99) == "MODE(99)"
    with pytest.raises(UnknownMode):
        encode_mode(APM, "OFFBOARD")


def test_px4_packs_main_and_sub_mode_into_the_heartbeat():
    assert heartbeat_custom_mode(PX4, "OFFBOARD") == 6 << 16
    assert heartbeat_custom_mode(PX4, "AUTO.LOITER") == 4 << 16 | 3 << 24
    assert heartbeat_custom_mode(PX4, "POSCTL") == 3 << 16
    for sub in PX4_AUTO_SUB_MODES:
        name = f"AUTO.{sub}"
        assert decode_mode(PX4, heartbeat_custom_mode(PX4, name)) == name
        assert decode_set_mode(PX4, *encode_mode(PX4, name)) == name
    assert encode_mode(PX4, "AUTO.RTL") == (4, 5)
    assert decode_mode(PX4, 9 << 16) == "MODE(9,0)"
    for bad in ("AUTO", "AUTO.NOPE", "POSCTL.LOITER", "GUIDED"):
        with pytest.raises(UnknownMode):
            encode_mode(PX4, bad)


def test_the_autopilot_is_told_by_the_heartbeat():
    assert autopilot_of(3) is APM and autopilot_of(12) is PX4 and autopilot_of(8) is None


def test_takeoff_sequences_follow_each_autopilot():
    steps = seq.takeoff_steps(APM, "STABILIZE", armed=False, altitude_m=1.5)
    assert [s.what for s in steps] == ["mode GUIDED", "arm", "takeoff"]
    assert steps[0].command == seq.MAV_CMD_DO_SET_MODE and steps[0].params[1] == 4
    assert steps[-1].command == seq.MAV_CMD_NAV_TAKEOFF and steps[-1].params[6] == 1.5
    assert [s.what for s in seq.takeoff_steps(APM, "GUIDED", armed=True, altitude_m=1.0)] == ["takeoff"]
    px4 = seq.takeoff_steps(PX4, "POSCTL", armed=False, altitude_m=1.0)
    assert [s.what for s in px4] == ["arm", "takeoff"] and math.isnan(px4[-1].params[6])
    assert seq.mode_steps(PX4, "AUTO.RTL", "AUTO.RTL") == []
    assert seq.mode_steps(PX4, "OFFBOARD", "AUTO.RTL")[0].params[1:3] == (4.0, 5.0)


@pytest.mark.parametrize(("result", "battery_low", "text", "want"), [
    (seq.MAV_RESULT_ACCEPTED, False, "", ActionResult.ACCEPTED),
    (seq.MAV_RESULT_IN_PROGRESS, False, "", ActionResult.ACCEPTED),
    (seq.MAV_RESULT_TEMPORARILY_REJECTED, False, "Preflight Fail: ekf2 not ready", ActionResult.DENIED_STATE),
    (seq.MAV_RESULT_DENIED, False, "", ActionResult.DENIED_STATE),
    (seq.MAV_RESULT_DENIED, True, "", ActionResult.DENIED_BATTERY),
    (seq.MAV_RESULT_FAILED, False, "PreArm: Battery 1 below minimum arming capacity", ActionResult.DENIED_BATTERY),
    (seq.MAV_RESULT_TEMPORARILY_REJECTED, True, "", ActionResult.DENIED_BATTERY),
    (seq.MAV_RESULT_FAILED, False, "PreArm: EKF3 waiting", ActionResult.FAILED),
    (seq.MAV_RESULT_UNSUPPORTED, True, "", ActionResult.UNSUPPORTED),
    (seq.MAV_RESULT_CANCELLED, False, "", ActionResult.FAILED),
    (None, False, "", ActionResult.TIMEOUT),
])
def test_command_acks_become_typed_results(result, battery_low, text, want):
    assert seq.ack_result(result, battery_low=battery_low, statustext=text) is want


def test_a_refusal_says_which_step_and_what_the_autopilot_said():
    step = seq.arm_step()
    assert seq.refusal_reason(step, 1, "Preflight Fail: low battery") == \
        "arm: TEMPORARILY_REJECTED (Preflight Fail: low battery)"
    assert "no COMMAND_ACK" in seq.refusal_reason(step, None)


@pytest.mark.parametrize(("autopilot", "armed", "landed", "mode", "want"), [
    (APM, False, seq.MAV_LANDED_STATE_IN_AIR, "GUIDED", FlightState.LANDED),
    (APM, True, seq.MAV_LANDED_STATE_ON_GROUND, "GUIDED", FlightState.LANDED),
    (APM, True, seq.MAV_LANDED_STATE_TAKEOFF, "GUIDED", FlightState.TAKING_OFF),
    (APM, True, seq.MAV_LANDED_STATE_IN_AIR, "GUIDED", FlightState.FLYING),
    (APM, True, seq.MAV_LANDED_STATE_IN_AIR, "RTL", FlightState.RETURNING),
    (APM, True, seq.MAV_LANDED_STATE_IN_AIR, "LAND", FlightState.LANDING),
    (PX4, True, seq.MAV_LANDED_STATE_ON_GROUND, "AUTO.TAKEOFF", FlightState.TAKING_OFF),
    (PX4, True, seq.MAV_LANDED_STATE_LANDING, "AUTO.RTL", FlightState.LANDING),
    (PX4, True, seq.MAV_LANDED_STATE_IN_AIR, "AUTO.LOITER", FlightState.FLYING),
])
def test_flight_state_from_armed_landed_state_and_mode(autopilot, armed, landed, mode, want):
    assert seq.flight_state(autopilot, armed, landed, mode) is want


def test_frames_put_the_vehicle_facing_the_operator_at_connect():
    heading = math.radians(270.0)  # facing west at home
    frames = seq.Frames.facing_operator((2.0, 0.0, 0.0), heading)
    assert frames.world_yaw(heading) == pytest.approx(-math.pi)
    forward = frames.ned_to_world_vector(*seq.body_to_ned(1.0, 0.0, 0.0, heading))
    left = frames.ned_to_world_vector(*seq.body_to_ned(0.0, 1.0, 0.0, heading))
    assert forward == pytest.approx((-1.0, 0.0, 0.0), abs=1e-9)  # towards the operator
    assert left == pytest.approx((0.0, -1.0, 0.0), abs=1e-9)  # the operator's right
    assert seq.body_to_ned(0.0, 0.0, 0.5, heading)[2] == -0.5
    assert frames.ned_to_world(0.0, 0.0, -1.0) == pytest.approx((2.0, 0.0, 1.0))
    point = (0.3, -1.2, 0.7)
    assert frames.ned_to_world(*frames.world_to_ned(*point)) == pytest.approx(point)
    assert seq.ned_to_body(*seq.body_to_ned(0.3, -0.4, 0.2, 1.1), 1.1) == pytest.approx((0.3, -0.4, 0.2))


def message(kind: str, src: tuple[int, int] = (1, 1), **fields):
    return SimpleNamespace(get_type=lambda: kind, get_srcSystem=lambda: src[0], get_srcComponent=lambda: src[1],
                           **fields)


def test_the_view_reads_the_vehicles_messages_and_ignores_a_ground_station():
    view = VehicleView()
    assert not view.update(message("HEARTBEAT", (255, 190), autopilot=8, type=6, base_mode=0, custom_mode=0), 1.0)
    assert view.autopilot is None
    assert view.update(message("HEARTBEAT", autopilot=12, type=2, base_mode=128 | 1,
                               custom_mode=heartbeat_custom_mode(PX4, "AUTO.LOITER")), 2.0)
    assert view.autopilot is PX4 and view.armed and view.mode == "AUTO.LOITER" and view.heartbeat_s == 2.0
    assert not view.update(message("ATTITUDE", (2, 1), yaw=1.0), 2.0)  # another vehicle
    view.update(message("ATTITUDE", yaw=math.radians(270.0)), 2.0)
    view.update(message("EXTENDED_SYS_STATE", landed_state=seq.MAV_LANDED_STATE_IN_AIR), 2.0)
    view.update(message("LOCAL_POSITION_NED", x=0.0, y=1.0, z=-1.2, vx=0.0, vy=0.5, vz=0.0), 2.0)
    view.update(message("SYS_STATUS", battery_remaining=80), 2.0)
    view.update(message("BATTERY_STATUS", battery_remaining=77), 2.0)
    view.update(message("STATUSTEXT", text="Armed"), 2.5)
    frames = seq.Frames.facing_operator((2.0, 0.0, 0.0), math.radians(270.0))
    state = view.vehicle_state(frames, 3.0)
    assert state.flight_state is FlightState.FLYING and state.battery_pct == 77.0
    # Facing west at home means facing the operator: west is world -x, so east is away from the operator.
    assert state.position_m == pytest.approx((3.0, 0.0, 1.2), abs=1e-9)
    assert state.velocity_mps == pytest.approx((0.5, 0.0, 0.0), abs=1e-9)
    assert state.yaw_rad == pytest.approx(-math.pi)
    assert view.texts_since(2.4) == "Armed" and view.texts_since(2.6) == ""


def test_without_local_position_the_view_places_the_vehicle_from_its_global_position():
    view = VehicleView(autopilot=APM)
    view.update(message("HOME_POSITION", latitude=-353632610, longitude=1491652300, altitude=584000), 1.0)
    north = round(math.degrees(2.0 / 6378137.0) * 1e7)
    view.update(message("GLOBAL_POSITION_INT", lat=-353632610 + north, lon=1491652300, alt=585000,
                        relative_alt=1000, vx=0, vy=0, vz=0, hdg=0), 1.0)
    assert view.ned == pytest.approx((2.0, 0.0, -1.0), abs=0.02)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def emulated(autopilot: Autopilot, battery_pct: float = 100.0, **changes) -> tuple[EmulatedAutopilot, Clock]:
    vehicle = SimVehicle(SimVehicleConfig(face_operator=False, setpoint_timeout_s=None, wind_sigma_mps=0.0,
                                          battery_start_pct=battery_pct, home_m=(2.0, 0.0, 0.0)))
    clock = Clock()
    return EmulatedAutopilot(vehicle, AutopilotConfig(autopilot=autopilot, ready_after_s=1.0, **changes),
                             clock=clock), clock


def fly(ap: EmulatedAutopilot, clock: Clock, seconds: float) -> None:
    for _ in range(round(seconds / 0.05)):
        ap.vehicle.step(0.05)
        clock.t += 0.05
        ap.tick()


def test_arming_waits_for_the_estimator_and_refuses_a_low_battery():
    ap, clock = emulated(PX4)
    assert ap.arm(True) == seq.MAV_RESULT_TEMPORARILY_REJECTED
    assert "ekf2" in ap.texts[-1][1]
    clock.t += 1.0
    assert ap.arm(True) == seq.MAV_RESULT_ACCEPTED and ap.armed
    low, low_clock = emulated(APM, battery_pct=12.0)
    low_clock.t += 1.0
    assert low.arm(True) == seq.MAV_RESULT_FAILED and "Battery" in low.texts[-1][1]
    assert low.arm(True, force=True) == seq.MAV_RESULT_ACCEPTED


def test_arducopter_takes_off_in_guided_only_and_stops_when_velocity_targets_stop():
    ap, clock = emulated(APM)
    clock.t += 1.0
    assert ap.arm(True) == seq.MAV_RESULT_ACCEPTED
    assert ap.takeoff() == seq.MAV_RESULT_FAILED  # in STABILIZE
    assert ap.change_mode("GUIDED") == seq.MAV_RESULT_ACCEPTED and ap.takeoff() == seq.MAV_RESULT_ACCEPTED
    fly(ap, clock, 4.0)
    assert ap.state().flight_state is FlightState.FLYING
    ap.velocity_target(0.5, 0.0, 0.0, 0.0)
    fly(ap, clock, 2.0)
    assert abs(ap.state().velocity_mps[1]) > 0.4  # north is world +y here
    fly(ap, clock, 3.0)  # past the 3 s GUIDED timeout
    assert abs(ap.state().velocity_mps[1]) < 0.05 and ap.mode == "GUIDED"


def test_px4_needs_a_setpoint_stream_for_offboard_and_lands_when_it_stops():
    ap, clock = emulated(PX4)
    clock.t += 1.0
    ap.arm(True)
    assert ap.takeoff() == seq.MAV_RESULT_ACCEPTED and ap.mode == "AUTO.TAKEOFF"
    fly(ap, clock, 4.0)
    assert ap.mode == "AUTO.LOITER"
    assert ap.change_mode("OFFBOARD") == seq.MAV_RESULT_TEMPORARILY_REJECTED
    assert "Offboard" in ap.texts[-1][1]
    ap.velocity_target(0.0, 0.0, 0.0, 0.0)
    assert ap.change_mode("OFFBOARD") == seq.MAV_RESULT_ACCEPTED
    fly(ap, clock, 1.5)  # no more setpoints: past COM_OF_LOSS_T
    assert ap.mode == "AUTO.LAND" and "offboard" in ap.texts[-1][1]
    fly(ap, clock, 5.0)
    assert ap.state().flight_state is FlightState.LANDED and not ap.armed  # and disarmed after landing


def test_an_armed_vehicle_left_on_the_ground_disarms_itself():
    ap, clock = emulated(APM)
    clock.t += 1.0
    ap.arm(True)
    fly(ap, clock, 10.5)
    assert not ap.armed
