"""The commander's range recovery: back towards the operator when the drone hovers out of reach of their gestures."""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from services.commander.main import CommanderSettings
from services.commander.recovery import APPROACH, RangeRecovery, VehicleView
from shared.messages import Action, FlightState

FLYING = FlightState.FLYING


def at(x: float, y: float = 0.0, state: FlightState = FLYING, overridden: bool = False) -> VehicleView:
    return VehicleView(state, (x, y, 1.0), overridden)


def recovery() -> RangeRecovery:
    return RangeRecovery(beyond_m=7.0, after_s=5.0, to_m=4.5, speed_mps=0.5)


def test_waits_for_an_unclear_spell_beyond_the_range_then_flies_straight_at_the_operator() -> None:
    r = recovery()
    for t in range(5):  # 0..4 s unclear at 9 m: not yet
        assert r.on_slot(float(t), commanded=False, vehicle=at(9.0)) is None
    spec = r.on_slot(5.0, commanded=False, vehicle=at(6.0 * 1.2, 5.4))
    assert spec is not None and spec.name == APPROACH and spec.action is Action.MOVE
    vx, vy, vz = spec.velocity_mps
    assert math.hypot(vx, vy) == pytest.approx(0.5) and vz == 0.0
    assert (vx, vy) == pytest.approx((-0.5 * 0.8, -0.5 * 0.6))  # along the line to the operator, not just "back"
    assert r.approaching


def test_inside_the_range_an_unclear_spell_only_holds() -> None:
    r = recovery()
    assert all(r.on_slot(float(t), commanded=False, vehicle=at(6.9)) is None for t in range(30))
    assert not r.approaching


def test_approach_keeps_going_until_within_to_m_then_holds_once() -> None:
    r = recovery()
    r.on_slot(0.0, False, at(9.0))
    assert r.on_slot(5.0, False, at(9.0)).name == APPROACH
    assert r.on_slot(6.0, False, at(6.8)).name == APPROACH  # below beyond_m, still above to_m: goes on
    hold = r.on_slot(7.0, False, at(4.4))
    assert hold is not None and hold.name == "hold" and hold.action is Action.HOVER
    assert not r.approaching
    assert r.on_slot(8.0, False, at(4.4)) is None  # arrived: nothing more of its own


def test_a_command_understood_on_the_way_ends_the_approach_and_restarts_the_wait() -> None:
    r = recovery()
    r.on_slot(0.0, False, at(9.0))
    assert r.on_slot(5.0, False, at(9.0)).name == APPROACH
    assert r.on_slot(6.0, commanded=True, vehicle=at(8.5)) is None
    assert not r.approaching
    for t in (7.0, 8.0, 9.0, 10.0):  # the wait starts again from the understood command
        assert r.on_slot(t, False, at(8.5)) is None
    assert r.on_slot(11.0, False, at(8.5)).name == APPROACH


@pytest.mark.parametrize("vehicle", [at(9.0, overridden=True), at(9.0, state=FlightState.RETURNING),
                                     at(9.0, state=FlightState.LANDED), at(9.0, state=FlightState.LANDING), None])
def test_never_while_the_safety_side_or_the_vehicle_is_in_charge(vehicle: VehicleView | None) -> None:
    r = recovery()
    r.on_slot(0.0, False, at(9.0))
    assert r.on_slot(5.0, False, at(9.0)).name == APPROACH
    assert r.on_slot(6.0, False, vehicle) is None and not r.approaching
    # and the wait starts over once the vehicle is back in the commander's hands
    assert r.on_slot(7.0, False, at(9.0)) is None
    assert r.on_slot(12.0, False, at(9.0)).name == APPROACH


def test_settings_build_it_or_turn_it_off_and_refuse_a_target_beyond_the_trigger() -> None:
    r = CommanderSettings().range_recovery(speed_mps=0.5)
    assert r is not None and (r.beyond_m, r.after_s, r.to_m) == (7.0, 5.0, 4.5)
    assert CommanderSettings(recover_after_s=None).range_recovery(0.5) is None
    with pytest.raises(ValidationError, match="recover_to_m"):
        CommanderSettings(recover_to_m=8.0)
    with pytest.raises(ValueError, match="to_m"):
        RangeRecovery(beyond_m=5.0, after_s=1.0, to_m=5.0, speed_mps=0.5)
