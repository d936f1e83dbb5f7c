"""The drone agent's rules are the same for every backend: the same DroneAgent core, flying the Tello emulator and
the MAVLink emulator (PX4 and ArduPilot) through their wire protocols, lands on a low battery at the configured
level, refuses a move out of the geofence, a stale command and more than the command rate allows, and hovers while
the vehicle's own reports are lost."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from waiting import wait_until

from services.drone_agent.agent import DroneAgent
from services.drone_agent.executor import ExecutorSettings
from services.drone_agent.geofence import Geofence
from services.drone_agent.vehicle import ActionResult, FlightState, Vehicle
from services.emulators.world import EmulatedWorld, WorldSettings
from shared.messages import Action, Command, Safety, Telemetry, now_ns
from shared.safety import Fault, SafetyLevel

LAND_AT_PCT = 20.0  # not the 15 % default: the level is a setting
START_PCT = 36.0  # take-off needs the landing level + 5 %
DRAIN_PCT_PER_S = 2.0  # a take-off takes a few seconds; then the landing level comes in a few more


def free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


TELEMETRY_LOST_S = 2.5
# The simulated operator's script: the take-off, then a hover during which the vehicle's reports stop for a while
# (what the emulator then sends: no Tello state string, no MAVLink attitude or position).
TELEMETRY_LOST_SCENARIO = f"""name: telemetry-lost
start: {{distance_m: 2.0}}
steps:
  - {{gesture: thumbs_up, command: takeoff}}
  - {{gesture: open_palm, command: hover, hold_s: 20, telemetry_lost: {{for_s: {TELEMETRY_LOST_S}}}}}
  - {{gesture: fist, command: land}}
"""


def emulated_world(battery_pct: float, scenario: str = "short-hop") -> EmulatedWorld:
    return EmulatedWorld(WorldSettings(scenario=scenario, imagery="landmark-templates", fps=2.0,
                                       battery_start_pct=battery_pct),
                         face_operator=False, setpoint_timeout_s=None,
                         battery_drain_flying_pct_per_s=DRAIN_PCT_PER_S)


@contextmanager
def running(world: EmulatedWorld, emulator: Any, vehicle: Vehicle) -> Iterator[None]:
    """Starts the world, then its emulator, then connects the backend; closes them the other way round."""
    world.start()
    emulator.start()
    vehicle.connect()
    try:
        yield
    finally:
        vehicle.close()
        emulator.close()
        world.close()


@contextmanager
def tello(battery_pct: float, scenario: str) -> Iterator[tuple[EmulatedWorld, Vehicle]]:
    from services.drone_agent.tello.backend import TelloConfig, TelloVehicle
    from services.emulators.tello import TelloEmulator, TelloEmulatorSettings

    world = emulated_world(battery_pct, scenario)
    state_port, video_port = free_udp(), free_udp()
    emulator = TelloEmulator(world, TelloEmulatorSettings(command_port=0, state_port=state_port,
                                                          video_port=video_port))
    vehicle = TelloVehicle(TelloConfig(host="127.0.0.1", command_port=emulator.command_port, bind="127.0.0.1",
                                       state_port=state_port, video_port=video_port,
                                       home_m=world.vehicle.state().home_m))
    with running(world, emulator, vehicle):
        yield world, vehicle


def mavlink(kind: str) -> Callable[[float, str], AbstractContextManager[tuple[EmulatedWorld, Vehicle]]]:
    @contextmanager
    def rig(battery_pct: float, scenario: str) -> Iterator[tuple[EmulatedWorld, Vehicle]]:
        from services.drone_agent.mavlink.backend import MavlinkConfig, create
        from services.drone_agent.mavlink.modes import Autopilot
        from services.emulators.mavlink import EmulatorConfig, MavlinkEmulator
        from services.emulators.mavlink_autopilot import AutopilotConfig

        world = emulated_world(battery_pct, scenario)
        port = free_udp()
        emulator = MavlinkEmulator(world, EmulatorConfig(
            autopilot=AutopilotConfig(autopilot=Autopilot(kind), ready_after_s=0.0), udp_ports=[port]))
        vehicle = create(MavlinkConfig(endpoint=f"udpin:127.0.0.1:{port}", home_m=world.vehicle.state().home_m,
                                       low_battery_pct=0.0), 10.0)
        with running(world, emulator, vehicle):
            yield world, vehicle
    return rig


BACKENDS = {"tello": tello, "px4": mavlink("px4"), "ardupilot": mavlink("ardupilot")}


@dataclass
class Flight:
    world: EmulatedWorld
    vehicle: Vehicle
    agent: DroneAgent
    seq: int = 0

    def command(self, action: Action, name: str, velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
                duration_s: float = 0.0, age_ms: float = 0.0) -> ActionResult:
        self.seq += 1
        t = now_ns()
        sent = t - int(age_ms * 1e6)
        ack = self.agent.on_command(Command(stamp_ns=sent, action=action, name=name, velocity_mps=velocity,
                                            duration_s=duration_s, publish_ns=sent, seq=self.seq, sender="test"), t)
        return ack.result

    def step(self) -> FlightState:
        return self.telemetry().flight_state

    def telemetry(self) -> Telemetry:
        self.agent.poll(time.monotonic())
        self.agent.on_safety(Safety(stamp_ns=now_ns(), level=SafetyLevel.NOMINAL), now_ns())
        return self.agent.tick(now_ns()).telemetry

    def truth(self) -> FlightState:
        return self.world.vehicle.state().flight_state

    def take_off(self) -> None:
        assert wait_until(lambda: self.vehicle.is_connected and self.step() is FlightState.LANDED, 10.0), \
            "the backend never connected to its emulator"
        assert self.command(Action.TAKEOFF, "takeoff") is ActionResult.ACCEPTED
        assert wait_until(lambda: self.step() is FlightState.FLYING, 15.0, step_s=0.05), self.vehicle.state()


@pytest.fixture(params=sorted(BACKENDS))
def flight(request, tmp_path) -> Iterator[Flight]:
    settings = ExecutorSettings(land_battery_pct=LAND_AT_PCT, geofence=Geofence(radius_m=3.0))
    low = request.node.get_closest_marker("low_battery") is not None
    scenario = "short-hop"
    if request.node.get_closest_marker("telemetry_lost") is not None:
        scenario = str(tmp_path / "telemetry-lost.yaml")
        Path(scenario).write_text(TELEMETRY_LOST_SCENARIO)
    with BACKENDS[request.param](START_PCT if low else 100.0, scenario) as (world, vehicle):
        agent = DroneAgent(vehicle, settings, vehicle_name=request.param)
        agent.on_safety(Safety(stamp_ns=now_ns(), level=SafetyLevel.NOMINAL), now_ns())
        yield Flight(world, vehicle, agent)


@pytest.mark.low_battery
def test_a_low_battery_lands_the_vehicle_at_the_configured_level(flight):
    flight.take_off()
    assert flight.world.vehicle.state().battery_pct > LAND_AT_PCT
    assert wait_until(lambda: flight.step() is not FlightState.FLYING or flight.truth() is not FlightState.FLYING,
                      15.0, step_s=0.05), "never landed on a low battery"
    landed_at = flight.world.vehicle.state().battery_pct
    assert LAND_AT_PCT - 2 * DRAIN_PCT_PER_S < landed_at <= LAND_AT_PCT + 0.5, landed_at
    assert wait_until(lambda: flight.step() is FlightState.LANDED and flight.truth() is FlightState.LANDED,
                      15.0, step_s=0.05)
    assert flight.command(Action.TAKEOFF, "takeoff") in (ActionResult.DENIED_FAILSAFE, ActionResult.DENIED_BATTERY)


def test_geofence_age_and_rate_are_checked_before_the_vehicle_hears_of_it(flight):
    assert flight.command(Action.MOVE, "forward", (0.3, 0.0, 0.0), 1.0) is ActionResult.DENIED_STATE
    flight.take_off()
    x0 = flight.world.vehicle.state().position_m[0]
    assert flight.command(Action.MOVE, "away", (1.0, 0.0, 0.0), 5.0) is ActionResult.DENIED_GEOFENCE
    assert flight.command(Action.MOVE, "away", (0.3, 0.0, 0.0), 0.5, age_ms=5_000) is ActionResult.EXPIRED
    results = [flight.command(Action.HOVER, "hover") for _ in range(15)]
    assert ActionResult.RATE_LIMITED in results and results[0] is ActionResult.ACCEPTED
    for _ in range(5):
        flight.step()
    assert abs(flight.world.vehicle.state().position_m[0] - x0) < 0.3  # no refused move was flown
    time.sleep(1.1)  # the rate window passes
    assert flight.command(Action.LAND, "land") is ActionResult.ACCEPTED
    assert wait_until(lambda: flight.step() is FlightState.LANDED and flight.truth() is FlightState.LANDED,
                      15.0, step_s=0.05)


# Both MAVLink personalities send the same attitude and position messages: PX4's stands for them.
@pytest.mark.telemetry_lost
@pytest.mark.parametrize("flight", ["tello", "px4"], indirect=True)
def test_lost_vehicle_reports_stop_a_move_and_the_flight_goes_on_once_they_are_back(flight):
    flight.take_off()
    # A long, slow move to the operator's left, still running when the reports stop (the scenario's next step).
    assert flight.command(Action.MOVE, "left", (0.0, 0.2, 0.0), 9.0) is ActionResult.ACCEPTED
    lost: list[Telemetry] = []
    assert wait_until(lambda: bool(lost.append(flight.telemetry()) or lost[-1].failsafe is Fault.TELEMETRY_LOST),
                      15.0, step_s=0.05), lost[-1]
    assert lost[-1].state_age_s > ExecutorSettings().telemetry_lost_s
    # The agent's failsafe shows at most one tick after the threshold (the ticks here come every 50 ms or so).
    assert lost[-1].state_age_s < ExecutorSettings().telemetry_lost_s + 0.3
    assert flight.command(Action.MOVE, "back", (-0.2, 0.0, 0.0), 1.0) is ActionResult.DENIED_FAILSAFE
    time.sleep(0.5)  # braking
    y0 = flight.world.vehicle.state().position_m[1]
    for _ in range(6):
        flight.telemetry()
        time.sleep(0.05)
    assert abs(flight.world.vehicle.state().position_m[1] - y0) < 0.05, "the vehicle flew on blind"
    assert wait_until(lambda: flight.telemetry().failsafe is None, TELEMETRY_LOST_S + 3.0, step_s=0.05)
    assert flight.telemetry().state_age_s < 0.5
    assert flight.command(Action.LAND, "land") is ActionResult.ACCEPTED
    assert wait_until(lambda: flight.step() is FlightState.LANDED and flight.truth() is FlightState.LANDED,
                      15.0, step_s=0.05)
