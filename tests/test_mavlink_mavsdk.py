"""MAVSDK 4.1.0 for Python (the native binding, ``mavsdk.asyncio``, no server process) flies the PX4 emulator as it
flies PX4 SITL: connect, wait for health, arm, take off, offboard velocity in the body frame and in NED, stop
offboard, land, disarmed. The emulator listens on free ports, so this runs beside anything on 14540.

Every wait is bounded (asyncio.wait_for), and the whole flight runs on a thread of its own that the test joins with
a time-out: a MAVSDK call that never returns fails the test instead of hanging it."""

from __future__ import annotations

import asyncio
import math
import threading
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from typing import Any, TypeVar

import pytest
from mavlink_rig import emulator

from services.drone_agent.mavlink.modes import Autopilot
from services.emulators.mavlink import MavlinkEmulator

pytest.importorskip("mavsdk.asyncio", reason="MAVSDK for Python (mavsdk==4.1.0, the clients extra) is not "
                    "installed: the PX4 emulator is not proven against it")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

T = TypeVar("T")
FLIGHT_LIMIT_S = 45.0


async def within(what: str, seconds: float, step: Awaitable[T]) -> T:
    try:
        return await asyncio.wait_for(step, seconds)
    except TimeoutError:
        raise AssertionError(f"MAVSDK: {what} not within {seconds} s") from None


async def first(what: str, seconds: float, updates: AsyncIterator[T], wanted: Callable[[T], bool]) -> T:
    """The first update that is ``wanted``, within ``seconds``; the subscription ends with it."""
    seen: list[T] = []

    async def scan() -> T:
        async for update in updates:
            seen[:] = [update]
            if wanted(update):
                return update
        raise AssertionError(f"MAVSDK: {what}: the subscription ended")

    try:
        return await asyncio.wait_for(scan(), seconds)
    except TimeoutError:
        raise AssertionError(f"MAVSDK: {what} not within {seconds} s; last update {seen}") from None
    finally:
        await updates.aclose()  # type: ignore[attr-defined]


def run_bounded(flight: Callable[[], Coroutine[Any, Any, None]], limit_s: float) -> None:
    """Runs ``flight`` on an event loop of its own thread; fails if it raised or is still running after ``limit_s``."""
    errors: list[BaseException] = []

    def go() -> None:
        try:
            asyncio.run(flight())
        except BaseException as exc:  # handed to the test's thread
            errors.append(exc)

    thread = threading.Thread(target=go, name="mavsdk-flight", daemon=True)
    thread.start()
    thread.join(limit_s)
    assert not thread.is_alive(), f"the MAVSDK flight was still running after {limit_s} s"
    if errors:
        raise errors[0]


def truth(emu: MavlinkEmulator) -> tuple[float, float, float]:
    return emu.world.vehicle.state().position_m


async def offboard_for(offboard: OffboardAsync, seconds: float, setpoint: Any) -> None:
    """Renews the setpoint at 10 Hz for ``seconds`` (MAVSDK also repeats the last one at 20 Hz)."""
    end = asyncio.get_running_loop().time() + seconds
    while asyncio.get_running_loop().time() < end:
        if isinstance(setpoint, VelocityNedYaw):
            await offboard.set_velocity_ned(setpoint)
        else:
            await offboard.set_velocity_body(setpoint)
        await asyncio.sleep(0.1)


def test_mavsdk_flies_the_px4_emulator_offboard():
    with emulator(Autopilot.PX4, ready_after_s=0.5) as emu:
        port = emu.udp_ports[0]

        async def flight() -> None:
            config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
            async with Mavsdk(config) as sdk:
                await within("connecting", 5.0, sdk.add_any_connection(f"udpin://127.0.0.1:{port}"))
                system = await within("finding the autopilot", 10.0, sdk.first_autopilot(timeout_s=8.0))
                assert system is not None, "MAVSDK found no autopilot"
                action, telemetry, offboard = ActionAsync(system), TelemetryAsync(system), OffboardAsync(system)
                await first("health (positions ok, armable)", 10.0, telemetry.subscribe_health(),
                            lambda h: h.is_global_position_ok and h.is_local_position_ok and h.is_armable)
                home = await first("home position", 5.0, telemetry.subscribe_home(), lambda h: h.latitude_deg != 0)
                assert home.latitude_deg == pytest.approx(47.397742, abs=1e-6)

                await within("arming", 5.0, action.arm())
                assert emu.autopilot.armed
                await within("take-off", 5.0, action.takeoff())
                await first("in air", 5.0, telemetry.subscribe_in_air(), bool)
                await first("take-off altitude", 10.0, telemetry.subscribe_position(),
                            lambda p: p.relative_altitude_m > 0.8)

                # PX4 refuses OFFBOARD until setpoints stream, so one goes first, as MAVSDK's docs ask.
                await offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
                await within("offboard start", 5.0, offboard.start())
                await first("flight mode OFFBOARD", 3.0, telemetry.subscribe_flight_mode(),
                            lambda m: m == FlightMode.OFFBOARD)
                assert emu.autopilot.mode == "OFFBOARD"
                heading = math.radians((await first("heading", 3.0, telemetry.subscribe_heading(),
                                                    lambda h: True)).heading_deg)
                # The emulated drone faces its operator (world -x) with north on the operator's left (world +y).
                assert heading == pytest.approx(math.radians(270.0), abs=0.05)

                before = truth(emu)
                await offboard_for(offboard, 1.5, VelocityBodyYawspeed(0.6, 0.0, 0.0, 0.0))  # forward: west
                middle = truth(emu)
                assert middle[0] - before[0] < -0.4 and abs(middle[1] - before[1]) < 0.25, (before, middle)
                await offboard_for(offboard, 1.5, VelocityNedYaw(0.6, 0.0, 0.0, 270.0))  # north: world +y
                after = truth(emu)
                assert after[1] - middle[1] > 0.4 and abs(after[2] - middle[2]) < 0.25, (middle, after)

                await within("offboard stop", 5.0, offboard.stop())
                await first("flight mode HOLD", 3.0, telemetry.subscribe_flight_mode(),
                            lambda m: m == FlightMode.HOLD)
                assert emu.autopilot.mode == "AUTO.LOITER"

                await within("land", 5.0, action.land())
                await first("on the ground", 10.0, telemetry.subscribe_in_air(), lambda flying: not flying)
                await first("disarmed", 8.0, telemetry.subscribe_armed(), lambda armed: not armed)
                assert truth(emu)[2] == 0.0 and not emu.autopilot.armed

        run_bounded(flight, FLIGHT_LIMIT_S)
