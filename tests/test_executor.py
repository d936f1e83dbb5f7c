import math
from dataclasses import dataclass, field

import pytest

from services.drone_agent.executor import CommandExecutor, ExecutorSettings, Geofence, operator_to_body
from services.drone_agent.vehicle import VehicleState
from shared.messages import Action, Command, FlightState, SafetyLevel

S = 1_000_000_000


@dataclass
class FakeVehicle:
    flight_state: FlightState = FlightState.LANDED
    position: tuple = (2.0, 0.0, 0.0)
    battery: float = 90.0
    calls: list = field(default_factory=list)

    def takeoff(self):
        self.calls.append("takeoff")
        self.flight_state = FlightState.FLYING
        self.position = (2.0, 0.0, 1.0)

    def land(self):
        self.calls.append("land")

    def hover(self):
        self.calls.append("hover")

    def return_home(self):
        self.calls.append("return_home")

    def set_body_velocity(self, forward, left, up, yaw_rate=0.0):
        self.calls.append(("velocity", forward, left, up))

    def state(self):
        return VehicleState(flight_state=self.flight_state, position_m=self.position, velocity_mps=(0, 0, 0),
                            yaw_rad=math.pi, battery_pct=self.battery, home_m=(2.0, 0.0, 0.0), time_s=0.0)

    def close(self):
        pass


def cmd(action, name=None, t=0, velocity=(0.0, 0.0, 0.0), duration=0.0, ttl_ms=500, seq=0):
    return Command(drone="sky1", seq=seq, stamp_ns=t, action=action, name=name or action.value,
                   velocity_mps=velocity, duration_s=duration, ttl_ms=ttl_ms, publish_ns=t)


def flying(settings=None):
    v = FakeVehicle()
    ex = CommandExecutor(v, settings)
    ex.on_safety(SafetyLevel.NOMINAL, "", 0)
    assert ex.on_command(cmd(Action.TAKEOFF), 0).accepted
    v.calls.clear()
    return v, ex


def test_operator_frame_to_body_frame():
    # facing the operator: away from them = the body's backwards; their left = the body's right
    assert operator_to_body((0.5, 0.0, 0.0), math.pi) == pytest.approx((-0.5, 0.0, 0.0))
    assert operator_to_body((0.0, 0.5, 0.2), math.pi) == pytest.approx((0.0, -0.5, 0.2))
    # turned 90 degrees to the left (facing +y): the operator's forward (+x) is the body's right
    assert operator_to_body((0.5, 0.0, 0.0), math.pi / 2) == pytest.approx((0.0, -0.5, 0.0))


def test_takeoff_needs_a_live_safety_monitor():
    ex = CommandExecutor(FakeVehicle())
    verdict = ex.on_command(cmd(Action.TAKEOFF), 0)
    assert not verdict.accepted and "safety monitor" in verdict.reason


def test_move_runs_for_its_duration_then_hovers():
    v, ex = flying()
    assert ex.on_command(cmd(Action.MOVE, "forward", S, (0.5, 0, 0), 1.2), S).accepted
    assert v.calls[0] == ("velocity", pytest.approx(-0.5), pytest.approx(0.0, abs=1e-9), 0.0)
    ex.on_safety(SafetyLevel.NOMINAL, "", 2 * S)
    ex.tick(2 * S)
    assert "hover" not in v.calls
    ex.tick(S + int(1.3 * S))
    assert v.calls[-1] == "hover"


def test_expired_command_is_refused():
    _, ex = flying()
    verdict = ex.on_command(cmd(Action.MOVE, "forward", 0, (0.5, 0, 0), 1.0, ttl_ms=300), int(0.4 * S))
    assert not verdict.accepted and "expired" in verdict.reason


def test_rate_cap():
    _, ex = flying(ExecutorSettings(max_commands_per_s=10))
    accepted = [ex.on_command(cmd(Action.HOVER, t=i * 1000), i * 1000).accepted for i in range(15)]
    assert sum(accepted) == 9  # the take-off used one of this second's ten


def test_safety_override_wins_over_commands():
    v, ex = flying()
    ex.on_safety(SafetyLevel.HOVER, "gestures stale", 10)
    assert v.calls[-1] == "hover"
    verdict = ex.on_command(cmd(Action.MOVE, "forward", 20, (0.5, 0, 0), 1.0), 20)
    assert not verdict.accepted and "safety override: hover" in verdict.reason
    ex.on_safety(SafetyLevel.LAND, "no commander for 10 s", 30)
    assert v.calls[-1] == "land"
    ex.on_safety(SafetyLevel.NOMINAL, "all clear", 40)
    assert ex.on_command(cmd(Action.HOVER, t=50), 50).accepted


def test_battery_failsafe_lands_and_refuses_everything():
    v, ex = flying()
    v.battery = 15.0
    ex.tick(S)
    assert v.calls[-1] == "land" and "battery" in ex.failsafe
    assert not ex.on_command(cmd(Action.MOVE, "up", S, (0, 0, 0.4), 1.0), S).accepted


def test_link_loss_returns_home():
    v, ex = flying(ExecutorSettings(link_loss_s=3.0))
    ex.tick(2 * S)
    assert "return_home" not in v.calls
    ex.tick(int(3.5 * S))
    assert v.calls[-1] == "return_home" and "link" in ex.failsafe


def test_an_agent_started_mid_flight_waits_link_loss_s_for_a_first_verdict():
    v = FakeVehicle(flight_state=FlightState.FLYING, position=(9.0, 0.0, 1.0))
    ex = CommandExecutor(v, ExecutorSettings(link_loss_s=3.0))
    ex.tick(10 * S)  # the first tick: no verdict yet, and none could have come
    ex.tick(12 * S)
    assert "return_home" not in v.calls and ex.failsafe is None
    ex.on_safety(SafetyLevel.NOMINAL, "", int(12.5 * S))
    ex.tick(15 * S)
    assert ex.failsafe is None
    ex.tick(16 * S)  # 3.5 s after the last verdict
    assert v.calls[-1] == "return_home" and "link" in ex.failsafe


def test_an_agent_that_never_heard_a_safety_monitor_goes_home_after_link_loss_s_and_refuses_takeoff():
    v = FakeVehicle(flight_state=FlightState.FLYING, position=(9.0, 0.0, 1.0))
    ex = CommandExecutor(v, ExecutorSettings(link_loss_s=3.0))
    ex.tick(0)
    ex.tick(int(3.5 * S))
    assert v.calls[-1] == "return_home"
    landed = CommandExecutor(FakeVehicle(), ExecutorSettings(link_loss_s=3.0))
    landed.tick(0)
    verdict = landed.on_command(cmd(Action.TAKEOFF, t=S), S)  # within link_loss_s of the start, still refused
    assert not verdict.accepted and "no safety monitor heard" in verdict.reason


def test_without_a_required_safety_monitor_takeoff_needs_none():
    ex = CommandExecutor(FakeVehicle(), ExecutorSettings(require_safety_monitor=False))
    ex.tick(0)
    assert ex.on_command(cmd(Action.TAKEOFF, t=S), S).accepted


def test_geofence_refuses_moves_out():
    v, ex = flying(ExecutorSettings(geofence=Geofence(radius_m=3.0, max_altitude_m=2.0)))
    verdict = ex.on_command(cmd(Action.MOVE, "forward", 0, (0.5, 0, 0), 1.2), 0)
    assert verdict.accepted  # 2 m -> 2.6 m from the operator, home is at 2 m: inside
    v.position = (4.8, 0.0, 1.0)
    verdict = ex.on_command(cmd(Action.MOVE, "forward", 0, (0.5, 0, 0), 1.2), 0)
    assert not verdict.accepted and "geofence" in verdict.reason
    verdict = ex.on_command(cmd(Action.MOVE, "up", 0, (0, 0, 0.4), 3.0), 0)
    assert not verdict.accepted and "ceiling" in verdict.reason


@pytest.mark.parametrize("action", [Action.MOVE, Action.HOVER, Action.LAND])
def test_nothing_but_takeoff_on_the_ground(action):
    v = FakeVehicle()
    ex = CommandExecutor(v)
    ex.on_safety(SafetyLevel.NOMINAL, "", 0)
    assert not ex.on_command(cmd(action, velocity=(0.5, 0, 0), duration=1.0), 0).accepted
    assert v.calls == []
