"""The simulated quadrotor: phases, limits, lag, gusts, battery and frames of reference."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from services.drone_agent.sim.physics import wrap_angle, yaw_facing_operator
from services.drone_agent.sim.vehicle import SimVehicle, SimVehicleConfig
from services.drone_agent.vehicle import ActionResult, BodyVelocity, FlightState, body_to_world, world_to_body

CALM = {"wind_sigma_mps": 0.0}


def body(forward: float = 0.0, left: float = 0.0, up: float = 0.0, yaw_rate: float = 0.0) -> BodyVelocity:
    return BodyVelocity(forward=forward, left=left, up=up, yaw_rate=yaw_rate)


def run_until(v: SimVehicle, done, limit_s: float, dt: float = 0.02) -> float:
    """Step until ``done(state)`` or ``limit_s`` of simulated time; returns the time it took (inf if not)."""
    start = v.state().time_s
    while v.state().time_s - start < limit_s:
        v.step(dt)
        if done(v.state()):
            return v.state().time_s - start
    return math.inf


def flying(config: SimVehicleConfig | None = None) -> SimVehicle:
    v = SimVehicle(config or SimVehicleConfig(**CALM))
    v.takeoff()
    assert run_until(v, lambda s: s.flight_state is FlightState.FLYING, 10.0) < 10.0
    v.hover()
    v.step(1.0)
    return v


def test_implements_the_protocol(tmp_path) -> None:
    from services.drone_agent.sim.backend import SimBackend
    from services.drone_agent.sim.world import SimWorld
    from services.drone_agent.vehicle import ScenarioReporter, Vehicle

    backend = SimBackend(SimWorld.from_scenario("short-hop", data_dir=tmp_path))
    assert isinstance(backend, Vehicle) and isinstance(backend, ScenarioReporter)
    assert backend.scenario_status(1).scenario == "short-hop" and not backend.is_connected
    v = SimVehicle()
    s = v.state()
    assert s.flight_state is FlightState.LANDED and s.position_m == s.home_m == (2.0, 0.0, 0.0)


def test_every_action_answers_with_its_result() -> None:
    v = SimVehicle(SimVehicleConfig(**CALM))
    assert (v.land(), v.hover(), v.return_home()) == (ActionResult.DENIED_LANDED,) * 3
    assert v.takeoff() is ActionResult.ACCEPTED
    assert v.takeoff() is ActionResult.DENIED_NOT_LANDED
    assert v.return_home() is ActionResult.ACCEPTED and v.return_home() is ActionResult.ACCEPTED  # already going
    assert v.land() is ActionResult.ACCEPTED and v.land() is ActionResult.ACCEPTED  # already landing
    assert v.return_home() is ActionResult.DENIED_STATE
    low = SimVehicle(SimVehicleConfig(battery_start_pct=4.0, **CALM))
    assert low.takeoff() is ActionResult.DENIED_BATTERY


def test_a_vehicle_may_start_hovering_above_home() -> None:
    v = SimVehicle(SimVehicleConfig(home_m=(9.0, 0.0, 0.0), start_flying=True, **CALM))
    s = v.state()
    assert s.flight_state is FlightState.FLYING and s.position_m == (9.0, 0.0, 1.0)
    v.step(2.0)  # no command: it holds where it is
    assert math.dist(v.state().position_m, (9.0, 0.0, 1.0)) < 0.05
    v.land()
    assert run_until(v, lambda st: st.flight_state is FlightState.LANDED, 10.0) < 10.0


def test_takeoff_reaches_altitude_in_a_realistic_time() -> None:
    v = SimVehicle(SimVehicleConfig(seed=3))
    v.takeoff()
    assert v.state().flight_state is FlightState.TAKING_OFF
    took = run_until(v, lambda s: s.flight_state is FlightState.FLYING, 10.0)
    # A Tello needs a few seconds: a second of spool-up, then a climb at well under a metre per second.
    assert 3.0 < took < 5.0
    assert abs(v.state().position_m[2] - 1.0) < 0.05


def test_velocity_follows_a_first_order_lag_and_respects_limits() -> None:
    # With no acceleration limit, the response to a step is 1 - exp(-t/τ): 63 % after τ = 0.3 s.
    v = flying(SimVehicleConfig(max_accel_xy_mps2=1000.0, **CALM))
    v.set_body_velocity(body(0.6, 0.0, 0.0))
    v.step(0.3)
    assert abs(math.hypot(*v.state().velocity_mps[:2]) / 0.6 - (1 - math.exp(-1))) < 0.03

    v = flying()
    applied = v.set_body_velocity(body(3.0, 4.0, -2.0, yaw_rate=9.0))
    assert (applied.forward, applied.left, applied.up) == pytest.approx((0.6, 0.8, -0.8))  # what the limits leave
    assert applied.yaw_rate == pytest.approx(math.radians(100.0))
    speeds = []
    for _ in range(150):  # 3 s asking for 5 m/s, far beyond the limit
        v.set_body_velocity(body(5.0, 0.0, 0.0))
        v.step(0.02)
        speeds.append(math.hypot(*v.state().velocity_mps[:2]))
    assert max(speeds) <= 1.0 + 1e-9
    assert speeds[-1] > 0.97
    accel = np.diff(speeds) / 0.02
    assert accel.max() <= 2.5 + 1e-6
    assert speeds[int(0.2 / 0.02)] < 0.6  # not there yet after 0.2 s: the lag is real

    climbs = []
    for _ in range(75):
        v.set_body_velocity(body(0.0, 0.0, 3.0))
        v.step(0.02)
        climbs.append(v.state().velocity_mps[2])
    assert max(climbs) <= 0.8 + 1e-9 and climbs[-1] > 0.75


def test_body_forward_flies_toward_the_operator_and_body_left_to_their_right() -> None:
    v = flying()
    x0, y0, _ = v.state().position_m
    assert abs(wrap_angle(v.state().yaw_rad - math.pi)) < 0.05  # facing the operator from +x
    for _ in range(100):
        v.set_body_velocity(body(0.5, 0.0, 0.0))
        v.step(0.02)
    x1, y1, _ = v.state().position_m
    assert x0 - x1 > 0.7 and abs(y1 - y0) < 0.05
    assert math.hypot(x1, y1) < math.hypot(x0, y0) - 0.7

    v = flying()
    for _ in range(50):
        v.set_body_velocity(body(0.0, 0.5, 0.0))
        v.step(0.02)
    assert v.state().position_m[1] < -0.3  # body left = world -y = the operator's right


def test_frame_helpers_round_trip() -> None:
    assert body_to_world(1.0, 0.0, math.pi) == pytest.approx((-1.0, 0.0), abs=1e-12)
    assert body_to_world(0.0, 1.0, math.pi) == pytest.approx((0.0, -1.0), abs=1e-12)
    assert world_to_body(*body_to_world(0.3, -0.7, 1.1), 1.1) == pytest.approx((0.3, -0.7))
    assert yaw_facing_operator((0.0, 2.0, 1.0)) == pytest.approx(-math.pi / 2)


def test_yaw_keeps_facing_the_operator_while_moving_sideways() -> None:
    v = flying()
    errors = []
    for _ in range(200):  # 4 s orbiting: body-left with the nose kept on the operator
        v.set_body_velocity(body(0.0, 0.6, 0.0))
        v.step(0.02)
        s = v.state()
        errors.append(abs(wrap_angle(s.yaw_rad - yaw_facing_operator(s.position_m))))
    assert abs(v.state().position_m[1]) > 1.0  # it did go round
    assert max(errors[25:]) < 0.15

    # A commanded yaw rate takes over from the face-the-operator loop.
    v.set_body_velocity(body(0.0, 0.0, 0.0, yaw_rate=0.5))
    yaw0 = v.state().yaw_rad
    v.step(0.5)
    assert wrap_angle(v.state().yaw_rad - yaw0) == pytest.approx(0.25, abs=0.02)


def test_hover_holds_position_under_gusts() -> None:
    def worst_drift(hold: bool, seed: int) -> float:
        v = flying(SimVehicleConfig(seed=seed, position_hold=hold, wind_sigma_mps=1.0))
        v.step(1.0)
        p0 = np.array(v.state().position_m)
        worst = 0.0
        for _ in range(200):  # 20 s
            v.step(0.1)
            worst = max(worst, float(np.linalg.norm(np.array(v.state().position_m) - p0)))
        return worst

    held = [worst_drift(True, s) for s in range(3)]
    free = [worst_drift(False, s) for s in range(3)]
    assert max(held) < 0.3
    # The gusts are real: without the hold the same wind carries the drone much farther.
    assert np.mean(free) > 2.0 * np.mean(held)
    assert max(free) > 0.3


def test_battery_drains_in_flight_and_idle() -> None:
    idle = SimVehicle(SimVehicleConfig(battery_start_pct=80.0, **CALM))
    idle.step(10.0)
    idle_loss = 80.0 - idle.state().battery_pct
    v = flying(SimVehicleConfig(battery_start_pct=80.0, **CALM))
    before = v.state().battery_pct
    v.step(10.0)
    flight_loss = before - v.state().battery_pct
    assert 0.0 < idle_loss < flight_loss
    assert flight_loss == pytest.approx(1.2, rel=0.05)  # about 13 minutes from full


def test_low_battery_lands_and_refuses_takeoff() -> None:
    v = flying(SimVehicleConfig(battery_start_pct=6.0, **CALM))
    assert run_until(v, lambda s: s.flight_state is FlightState.LANDED, 30.0) < 30.0
    assert v.state().battery_pct <= 5.0
    v.takeoff()
    v.step(0.5)
    assert v.state().flight_state is FlightState.LANDED
    assert any("refused" in text for _, text in v.events)


def test_land_takes_realistic_time_and_ends_on_the_ground() -> None:
    v = flying()
    v.land()
    assert v.state().flight_state is FlightState.LANDING
    took = run_until(v, lambda s: s.position_m[2] == 0.0, 10.0)
    assert 1.5 < took < 5.0
    assert v.state().flight_state is FlightState.LANDING  # touched down, motors still spinning down
    took = run_until(v, lambda s: s.flight_state is FlightState.LANDED, 2.0)
    assert 0.4 < took < 0.7
    s = v.state()
    assert s.position_m[2] == 0.0 and s.velocity_mps == (0.0, 0.0, 0.0)
    assert v.set_body_velocity(body(1.0, 0.0, 0.0)) == BodyVelocity()  # on the ground a setpoint moves nothing
    v.step(1.0)
    assert v.state().position_m == s.position_m


def test_return_home_flies_back_above_home_then_lands() -> None:
    v = flying()
    for _ in range(100):
        v.set_body_velocity(body(-0.8, 0.6, 0.3))  # away from the operator, to their left, and up
        v.step(0.02)
    away = v.state().position_m
    assert math.dist(away[:2], v.state().home_m[:2]) > 1.0
    v.return_home()
    assert v.state().flight_state is FlightState.RETURNING
    v.set_body_velocity(body(1.0, 0.0, 0.0))  # the return is not interrupted by stray setpoints
    heights = []
    for _ in range(1000):  # at most 20 s
        v.step(0.02)
        if v.state().flight_state is not FlightState.RETURNING:
            break
        heights.append(v.state().position_m[2])
    s = v.state()
    assert s.flight_state is FlightState.LANDING
    assert math.dist(s.position_m[:2], s.home_m[:2]) < 0.15
    assert min(heights) > away[2] - 0.1  # it flew back at altitude and only then descends
    assert run_until(v, lambda s: s.flight_state is FlightState.LANDED, 10.0) < 10.0
    assert math.dist(v.state().position_m, v.state().home_m) < 0.15


def test_altitude_floor_and_ceiling() -> None:
    v = flying(SimVehicleConfig(max_altitude_m=2.0, **CALM))
    for _ in range(300):
        v.set_body_velocity(body(0.0, 0.0, 0.8))
        v.step(0.02)
    assert 1.95 < v.state().position_m[2] <= 2.0
    for _ in range(400):
        v.set_body_velocity(body(0.0, 0.0, -0.8))
        v.step(0.02)
    assert 0.3 <= v.state().position_m[2] < 0.35


def test_a_stale_setpoint_times_out_into_a_hover() -> None:
    v = flying()
    v.set_body_velocity(body(-0.8, 0.0, 0.0))  # body back: away from the operator
    v.step(2.9)
    assert math.hypot(*v.state().velocity_mps[:2]) > 0.7  # a held setpoint is kept for the timeout
    v.step(1.5)
    assert math.hypot(*v.state().velocity_mps[:2]) < 0.05
    assert any("timed out" in text for _, text in v.events)


def test_same_seed_same_flight() -> None:
    def fly(seed: int) -> tuple[float, float, float]:
        v = flying(SimVehicleConfig(seed=seed))
        for _ in range(50):
            v.set_body_velocity(body(0.3, 0.2, 0.0))
            v.step(0.05)
        return v.state().position_m

    assert fly(7) == fly(7)
    assert fly(7) != fly(8)


def test_background_thread_runs_in_real_time_and_is_closed() -> None:
    v = SimVehicle(SimVehicleConfig(**CALM))
    v.start()
    try:
        with pytest.raises(RuntimeError):
            v.step(0.01)
        v.takeoff()
        time.sleep(0.5)
        s = v.state()
        assert 0.3 < s.time_s < 1.5
        assert s.flight_state is FlightState.TAKING_OFF
    finally:
        v.close()
    t = v.state().time_s
    time.sleep(0.05)
    assert v.state().time_s == t  # stopped
    v.close()  # idempotent
