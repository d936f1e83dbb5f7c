"""An action the vehicle refuses after it was accepted (a Tello answering `takeoff` only once it climbed, an autopilot
refusing a mode later) is acknowledged on cmd/ack as the command that started it, with the vehicle's result."""

from __future__ import annotations

from test_vehicle_backend import IdealConfig, IdealPointMass

from services.drone_agent.agent import DroneAgent
from services.drone_agent.executor import ExecutorSettings
from services.drone_agent.vehicle import ActionOutcome, LateOutcomes
from shared.messages import Action, ActionResult, Command, Safety
from shared.safety import SafetyLevel

S = 1_000_000_000


class LateRefusals(IdealPointMass):
    """The ideal point mass, with outcomes the test hands it as the vehicle's later answers."""

    def __init__(self) -> None:
        super().__init__(IdealConfig())
        self.pending: list[ActionOutcome] = []

    def outcomes(self) -> list[ActionOutcome]:
        out, self.pending = self.pending, []
        return out


def agent_in_the_air() -> tuple[DroneAgent, LateRefusals, Command]:
    vehicle = LateRefusals()
    vehicle.connect()
    agent = DroneAgent(vehicle, ExecutorSettings(), vehicle_name="late")
    agent.on_safety(Safety(stamp_ns=S, level=SafetyLevel.NOMINAL, reason="ok"), S)
    takeoff = Command(stamp_ns=S, seq=7, sender="commander-1", action=Action.TAKEOFF, name="takeoff", publish_ns=S)
    ack = agent.on_command(takeoff, S)
    assert ack.accepted
    return agent, vehicle, takeoff


def test_the_vehicle_is_seen_to_report_late_outcomes():
    assert isinstance(LateRefusals(), LateOutcomes)


def test_a_later_refusal_is_acknowledged_as_the_command_that_started_it():
    agent, vehicle, takeoff = agent_in_the_air()
    vehicle.pending = [ActionOutcome(action=Action.TAKEOFF, result=ActionResult.FAILED, reason="error Motor stop")]
    readings = agent.tick(2 * S)
    assert len(readings.late_acks) == 1
    ack = readings.late_acks[0]
    assert (ack.command_seq, ack.command_sender, ack.name) == (7, "commander-1", "takeoff")
    assert ack.result is ActionResult.FAILED and not ack.accepted
    assert "error Motor stop" in ack.reason
    assert ack.stamp_ns == takeoff.stamp_ns and ack.received_ns == 2 * S
    assert agent.tick(3 * S).late_acks == ()  # each outcome is acknowledged once


def test_plain_success_is_not_acknowledged_twice():
    agent, vehicle, _ = agent_in_the_air()
    vehicle.pending = [ActionOutcome(action=Action.TAKEOFF, result=ActionResult.ACCEPTED, reason="ok")]
    assert agent.tick(2 * S).late_acks == ()


def test_an_outcome_no_command_started_has_an_empty_sender():
    agent, vehicle, _ = agent_in_the_air()
    vehicle.pending = [ActionOutcome(action=Action.RETURN_HOME, result=ActionResult.TIMEOUT, reason="no reply")]
    (ack,) = agent.tick(2 * S).late_acks
    assert (ack.name, ack.command_sender, ack.result) == ("return_home", "", ActionResult.TIMEOUT)
