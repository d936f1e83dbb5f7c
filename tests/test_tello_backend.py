"""The Tello backend against the Tello emulator (and a mute or refusing fake Tello) in this process, on free
127.0.0.1 ports; and the DroneAgent core flying through the emulator's wire protocol."""

from __future__ import annotations

import itertools
import socket
import threading
import time
from collections.abc import Iterator

import pytest
from waiting import wait_until

from services.drone_agent.agent import DroneAgent
from services.drone_agent.tello.backend import TelloConfig, TelloVehicle
from services.drone_agent.tello.protocol import TelloState, format_state
from services.drone_agent.vehicle import ActionResult, BodyVelocity, FlightState
from services.emulators.tello import TelloEmulator, TelloEmulatorSettings, make_world
from services.emulators.world import EmulatedWorld, WorldSettings
from shared.messages import Action, Command, Safety, now_ns
from shared.safety import SafetyLevel


def free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rig:
    def __init__(self, world: EmulatedWorld, emulator: TelloEmulator, vehicle: TelloVehicle) -> None:
        self.world, self.emulator, self.vehicle = world, emulator, vehicle

    def flying(self) -> bool:
        return self.vehicle.state().flight_state is FlightState.FLYING

    def truth(self) -> FlightState:
        return self.world.vehicle.state().flight_state


@pytest.fixture()
def rig() -> Iterator[Rig]:
    world = make_world(WorldSettings(imagery="landmark-templates", fps=5), None)  # type: ignore[arg-type]
    state_port, video_port = free_udp(), free_udp()
    emulator = TelloEmulator(world, TelloEmulatorSettings(command_port=0, state_port=state_port,
                                                          video_port=video_port, auto_land_s=1.5))
    vehicle = TelloVehicle(TelloConfig(host="127.0.0.1", command_port=emulator.command_port, bind="127.0.0.1",
                                       state_port=state_port, video_port=video_port, keepalive_s=0.5,
                                       home_m=world.vehicle.state().home_m))
    world.start()
    emulator.start()
    vehicle.connect()
    try:
        assert wait_until(lambda: vehicle.is_connected, 3.0)
        yield Rig(world, emulator, vehicle)
    finally:
        vehicle.close()
        emulator.close()
        world.close()


def test_takeoff_move_keepalive_video_and_land_through_the_emulator(rig):
    v = rig.vehicle
    assert v.set_body_velocity(BodyVelocity(forward=0.5)) == BodyVelocity()  # before take-off: never sent
    assert v.hover() is ActionResult.DENIED_LANDED
    assert not any(c.startswith("rc") for c in rig.emulator.received)
    assert v.takeoff() is ActionResult.ACCEPTED  # the Tello answers once it has climbed
    assert v.takeoff() is ActionResult.DENIED_NOT_LANDED
    assert wait_until(rig.flying, 8.0)
    assert [o.result for o in v.outcomes()] == [ActionResult.ACCEPTED]
    x0 = rig.world.vehicle.state().position_m[0]
    applied = v.set_body_velocity(BodyVelocity(forward=0.5, left=3.0))
    assert applied.forward == pytest.approx(0.5) and applied.left == pytest.approx(1.0)  # clamped to the stick
    time.sleep(1.0)
    assert v.hover() is ActionResult.ACCEPTED
    truth = rig.world.vehicle.state()
    assert x0 - truth.position_m[0] > 0.2  # facing the operator: forward is world -x
    assert v.state().position_m[0] == pytest.approx(truth.position_m[0], abs=0.25)  # dead-reckoned
    assert v.state().position_m[2] == pytest.approx(truth.position_m[2], abs=0.05)
    # the emulator lands after 1.5 s without a command: the keep-alive keeps it up
    time.sleep(3.0)
    assert rig.truth() is FlightState.FLYING and rig.flying()
    sent = list(v.link.sent)
    assert sum(1 for c in sent if c.startswith("rc")) >= 3
    # video: the newest frame once, with its capture time from the emulator's SEI
    assert wait_until(lambda: v.video.decoder.decoded >= 3, 5.0)
    image = v.camera.read()
    assert image is not None and v.camera.read() is None
    assert image.bgr.shape[2] == 3 and 0 < (time.time_ns() - image.capture_ns) / 1e9 < 0.6
    time.sleep(1.0)
    dropped = v.video.decoder.dropped
    image = v.camera.read()
    assert image is not None and (time.time_ns() - image.capture_ns) / 1e9 < 0.5 and dropped >= 3
    assert v.land() is ActionResult.ACCEPTED
    assert v.land() is ActionResult.ACCEPTED  # a land repeated while landing is the same land, not a second one
    assert wait_until(lambda: v.state().flight_state is FlightState.LANDED, 6.0)
    assert rig.truth() is FlightState.LANDED
    assert list(v.link.sent).count("land") == 1
    assert all(o.result is ActionResult.ACCEPTED for o in v.outcomes())
    # never more than 10 datagrams a second to the vehicle
    stamps = rig.emulator.received_at
    assert all(b - a > 0.08 for a, b in itertools.pairwise(stamps))


class FakeTello:
    """Answers from a script (a command missing from it is never answered) and sends a state string at 10 Hz."""

    def __init__(self, answers: dict[str, str], state_port: int, bat: int = 80) -> None:
        self.answers, self.state_port, self.bat = answers, state_port, bat
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.received: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        client = None
        while not self._stop.is_set():
            try:
                data, client = self.sock.recvfrom(1024)
                command = data.decode()
                self.received.append(command)
                if command in self.answers:
                    self.sock.sendto(self.answers[command].encode(), client)
            except TimeoutError:
                pass
            if client is not None:
                self.sock.sendto(format_state(TelloState(bat=self.bat)), ("127.0.0.1", self.state_port))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.sock.close()


def fake_rig(answers: dict[str, str], bat: int = 80, **config) -> tuple[FakeTello, TelloVehicle]:
    state_port = free_udp()
    fake = FakeTello(answers, state_port, bat)
    vehicle = TelloVehicle(TelloConfig(host="127.0.0.1", command_port=fake.port, bind="127.0.0.1",
                                       state_port=state_port, video_port=free_udp(), **config))
    vehicle.connect()
    assert wait_until(lambda: vehicle.is_connected, 3.0)
    return fake, vehicle


def test_error_motor_stop_is_a_typed_failure_and_no_reply_is_a_late_timeout():
    fake, v = fake_rig({"command": "ok", "streamon": "ok", "takeoff": "error Motor stop"})
    try:
        assert v.takeoff() is ActionResult.FAILED
        assert v.state().flight_state is FlightState.LANDED
    finally:
        v.close()
        fake.close()
    fake, v = fake_rig({"command": "ok", "streamon": "ok"}, manoeuvre_timeout_s=0.8)
    try:
        assert v.takeoff() is ActionResult.ACCEPTED  # no answer within action_wait_s
        assert wait_until(lambda: v.state().flight_state is FlightState.LANDED, 3.0)
        outcomes = v.outcomes()
        assert [(o.action, o.result) for o in outcomes] == [(Action.TAKEOFF, ActionResult.TIMEOUT)]
        assert v.outcomes() == []
    finally:
        v.close()
        fake.close()


def test_takeoff_on_a_low_battery_is_never_sent():
    fake, v = fake_rig({"command": "ok", "streamon": "ok", "takeoff": "ok"}, bat=6)
    try:
        assert v.takeoff() is ActionResult.DENIED_BATTERY
        assert "takeoff" not in fake.received
    finally:
        v.close()
        fake.close()


def test_the_drone_agent_flies_through_the_emulator_with_typed_acks(rig):
    agent = DroneAgent(rig.vehicle, vehicle_name="tello")
    agent.on_safety(Safety(stamp_ns=now_ns(), level=SafetyLevel.NOMINAL), now_ns())

    def command(action: Action, name: str, velocity=(0.0, 0.0, 0.0), duration_s=0.0) -> Command:
        t = now_ns()
        return Command(stamp_ns=t, action=action, name=name, velocity_mps=velocity, duration_s=duration_s,
                       publish_ns=t, seq=1, sender="test")

    def step() -> bool:
        agent.poll(time.monotonic())
        agent.on_safety(Safety(stamp_ns=now_ns(), level=SafetyLevel.NOMINAL), now_ns())
        readings = agent.tick(now_ns())
        return readings.telemetry.flight_state is FlightState.FLYING

    early = agent.on_command(command(Action.MOVE, "forward", (0.5, 0.0, 0.0), 1.0), now_ns())
    assert early.result is ActionResult.DENIED_STATE
    assert agent.on_command(command(Action.TAKEOFF, "takeoff"), now_ns()).result is ActionResult.ACCEPTED
    assert wait_until(step, 8.0, step_s=0.05)
    move = agent.on_command(command(Action.MOVE, "away", (0.4, 0.0, 0.0), 0.8), now_ns())
    assert move.result is ActionResult.ACCEPTED
    x0 = rig.world.vehicle.state().position_m[0]
    wait_until(lambda: step() and False, 1.2, step_s=0.05)
    assert rig.world.vehicle.state().position_m[0] - x0 > 0.15  # away from the operator: world +x
    assert agent.on_command(command(Action.LAND, "land"), now_ns()).result is ActionResult.ACCEPTED
    assert wait_until(lambda: not step() and rig.truth() is FlightState.LANDED, 6.0, step_s=0.05)
    assert agent.tick(now_ns()).late_acks == ()
