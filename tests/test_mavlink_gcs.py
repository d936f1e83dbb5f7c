"""pymavlink's mavutil as a ground station (what MAVProxy is built on) flies the ArduPilot emulator as it flies
ArduCopter SITL: udp as MAVProxy's output and tcp as SITL's 5760 serve it, both on free ports here. GUIDED, arm,
NAV_TAKEOFF, a velocity target away from home, RTL back to the ground and disarmed; over tcp, the heartbeat, a mode
change, a refused one and an arming refusal with its PreArm text.

mavutil's own waits (``motors_armed_wait``) have no time-out, so they run on a thread joined with one; every other
wait reads messages against a deadline."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from mavlink_rig import emulator
from pymavlink import mavutil

from services.drone_agent.mavlink.modes import Autopilot
from services.emulators.mavlink import MavlinkEmulator

mav = mavutil.mavlink
GCS_SYSTEM = 255  # MAVProxy's and Mission Planner's system id


@contextmanager
def ground_station(endpoint: str) -> Iterator[Any]:
    conn = mavutil.mavlink_connection(endpoint, source_system=GCS_SYSTEM)
    try:
        yield conn
    finally:
        conn.close()


def receive(conn: Any, kind: str, timeout_s: float, wanted: Callable[[Any], bool] = lambda m: True) -> Any:
    """The first ``kind`` message that is ``wanted`` within ``timeout_s``; fails with the last one seen."""
    deadline = time.monotonic() + timeout_s
    last = None
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(type=kind, blocking=True, timeout=min(left, 0.5))
        if msg is None:
            continue
        last = msg
        if wanted(msg):
            return msg
    raise AssertionError(f"no {kind} as wanted within {timeout_s} s; last: {last}")


def bounded(what: str, wait: Callable[[], Any], timeout_s: float) -> None:
    """Runs one of mavutil's unbounded waits on a daemon thread; fails if it has not returned in ``timeout_s``."""
    thread = threading.Thread(target=wait, name=f"gcs-{what}", daemon=True)
    thread.start()
    thread.join(timeout_s)
    assert not thread.is_alive(), f"mavutil's {what} did not return within {timeout_s} s"


def ack_of(conn: Any, command: int, timeout_s: float = 3.0) -> Any:
    return receive(conn, "COMMAND_ACK", timeout_s, lambda m: m.command == command)


def set_mode(conn: Any, mode: str) -> None:
    conn.set_mode(mode)
    ack = ack_of(conn, mav.MAV_CMD_DO_SET_MODE)
    assert ack.result == mav.MAV_RESULT_ACCEPTED, ack
    receive(conn, "HEARTBEAT", 3.0, lambda m: m.custom_mode == conn.mode_mapping()[mode])
    assert conn.flightmode == mode


def truth(emu: MavlinkEmulator) -> tuple[float, float, float]:
    return emu.world.vehicle.state().position_m


def test_a_ground_station_flies_guided_takeoff_and_rtl_over_udp():
    with emulator(Autopilot.ARDUPILOT) as emu, \
            ground_station(f"udpin:127.0.0.1:{emu.udp_ports[0]}") as gcs:
        beat = gcs.wait_heartbeat(timeout=5.0)
        assert beat is not None, "no heartbeat within 5 s"
        assert beat.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA and beat.type == mav.MAV_TYPE_QUADROTOR
        assert gcs.flightmode == "STABILIZE" and gcs.target_system == 1
        home = truth(emu)

        set_mode(gcs, "GUIDED")
        gcs.arducopter_arm()
        assert ack_of(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM).result == mav.MAV_RESULT_ACCEPTED
        bounded("motors_armed_wait", gcs.motors_armed_wait, 3.0)
        assert gcs.motors_armed()

        gcs.mav.command_long_send(gcs.target_system, gcs.target_component, mav.MAV_CMD_NAV_TAKEOFF, 0,
                                  0, 0, 0, math.nan, math.nan, math.nan, 1.0)
        assert ack_of(gcs, mav.MAV_CMD_NAV_TAKEOFF).result == mav.MAV_RESULT_ACCEPTED
        receive(gcs, "GLOBAL_POSITION_INT", 10.0, lambda m: m.relative_alt > 900)  # mm above home
        receive(gcs, "LOCAL_POSITION_NED", 2.0, lambda m: m.z < -0.9)

        # A velocity target north for a second and a half (north is the emulated operator's left: world +y).
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            gcs.mav.set_position_target_local_ned_send(0, gcs.target_system, gcs.target_component,
                                                       mav.MAV_FRAME_LOCAL_NED, 0b0000_1101_1100_0111,
                                                       0, 0, 0, 0.8, 0, 0, 0, 0, 0, 0, 0)
            time.sleep(0.1)
        away = truth(emu)
        assert away[1] - home[1] > 0.5, (home, away)

        set_mode(gcs, "RTL")
        bounded("motors_disarmed_wait", gcs.motors_disarmed_wait, 15.0)
        back = truth(emu)
        assert back[2] == 0.0 and math.dist(back[:2], home[:2]) < 0.3, (home, back)
        assert not emu.autopilot.armed


def test_a_ground_station_over_tcp_sees_ardupilot_changes_mode_and_is_refused_arming():
    with emulator(Autopilot.ARDUPILOT, tcp=True, ready_after_s=30.0) as emu:
        assert emu.tcp_address is not None
        with ground_station(f"tcp:127.0.0.1:{emu.tcp_address[1]}") as gcs:
            beat = gcs.wait_heartbeat(timeout=5.0)
            assert beat is not None, "no heartbeat over tcp within 5 s"
            assert beat.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
            set_mode(gcs, "LOITER")
            assert emu.autopilot.mode == "LOITER"
            gcs.set_mode("AUTO")  # no mission here: refused, and the heartbeat stays in LOITER
            assert ack_of(gcs, mav.MAV_CMD_DO_SET_MODE).result != mav.MAV_RESULT_ACCEPTED
            assert receive(gcs, "HEARTBEAT", 2.0).custom_mode == gcs.mode_mapping()["LOITER"]

            gcs.arducopter_arm()
            ack = ack_of(gcs, mav.MAV_CMD_COMPONENT_ARM_DISARM)
            assert ack.result == mav.MAV_RESULT_FAILED, ack
            text = receive(gcs, "STATUSTEXT", 2.0, lambda m: "PreArm" in m.text)
            assert text.severity == mav.MAV_SEVERITY_CRITICAL
            assert not gcs.motors_armed() and not emu.autopilot.armed
