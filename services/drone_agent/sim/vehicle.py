"""A simulated quadrotor behind the flight half of the :class:`~services.drone_agent.vehicle.Vehicle` interface.

The physics are :class:`~services.drone_agent.sim.physics.FlightModel`'s; this is what a backend says about them:
each action's typed result, the setpoint applied after the speed limits, and the clock. Two ways to drive it:

* ``step(dt)``: deterministic, for tests and for a simulation that owns its clock (same seed, same flight);
* ``start()`` (``connect()``): a background thread steps the physics at ``physics_hz`` (100 Hz) in real time;
  setpoint calls and ``state()`` are then safe from any thread.  ``step`` refuses to run while the thread owns the
  clock.

Camera and operator are not here: :mod:`services.drone_agent.sim.backend` puts the three together.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from services.drone_agent.sim.physics import FlightModel, SimVehicleConfig
from services.drone_agent.vehicle import ActionResult, BodyVelocity, FlightState, VehicleState

__all__ = ["SimVehicle", "SimVehicleConfig"]


class SimVehicle:
    """A simulated quadrotor; see the module docstring. Not a context manager on purpose: ``close()`` is
    part of the protocol and is idempotent."""

    def __init__(self, config: SimVehicleConfig | None = None) -> None:
        self.config = config or SimVehicleConfig()
        self._model = FlightModel(self.config)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def events(self) -> deque[tuple[float, str]]:
        """Refused commands and phase changes, so a test or a log can tell why nothing happened."""
        return self._model.events

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> None:
        self.start()

    @property
    def is_connected(self) -> bool:
        return self._thread is not None

    def close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)

    # ------------------------------------------------------------------ actions
    def takeoff(self) -> ActionResult:
        with self._lock:
            m = self._model
            if m.flight_state is not FlightState.LANDED:
                m.event(f"takeoff ignored: {m.flight_state}")
                return ActionResult.DENIED_NOT_LANDED
            if m.battery_pct <= self.config.battery_land_pct:
                m.event(f"takeoff refused: battery {m.battery_pct:.1f}%")
                return ActionResult.DENIED_BATTERY
            m.begin_takeoff()
            return ActionResult.ACCEPTED

    def land(self) -> ActionResult:
        with self._lock:
            if self._model.flight_state is FlightState.LANDED:
                return ActionResult.DENIED_LANDED
            if self._model.flight_state is not FlightState.LANDING:
                self._model.begin_landing()
            return ActionResult.ACCEPTED

    def hover(self) -> ActionResult:
        with self._lock:
            self._model.set_setpoint((0.0, 0.0, 0.0), 0.0)
            landed = self._model.flight_state is FlightState.LANDED
            return ActionResult.DENIED_LANDED if landed else ActionResult.ACCEPTED

    def return_home(self) -> ActionResult:
        with self._lock:
            m = self._model
            if m.flight_state in (FlightState.FLYING, FlightState.TAKING_OFF):
                m.begin_return()
                return ActionResult.ACCEPTED
            m.event(f"return_home ignored: {m.flight_state}")
            match m.flight_state:
                case FlightState.RETURNING:
                    return ActionResult.ACCEPTED  # already on its way
                case FlightState.LANDED:
                    return ActionResult.DENIED_LANDED
                case _:
                    return ActionResult.DENIED_STATE

    def set_body_velocity(self, setpoint: BodyVelocity) -> BodyVelocity:
        """Only obeyed while FLYING: during takeoff, landing and return-home the vehicle flies its own phase, as a
        Tello does, and a setpoint sent then is dropped when the phase ends (what it applies then is no motion).
        A non-zero ``yaw_rate`` overrides the face-the-operator yaw loop for as long as it is set. Returns the
        setpoint within the speed limits; near the altitude floor and ceiling the climb or descent slows further."""
        with self._lock:
            self._model.set_setpoint((setpoint.forward, setpoint.left, setpoint.up), setpoint.yaw_rate)
            if self._model.flight_state is not FlightState.FLYING:
                return BodyVelocity()
        c = self.config
        horizontal = math.hypot(setpoint.forward, setpoint.left)
        scale = c.max_speed_xy_mps / horizontal if horizontal > c.max_speed_xy_mps else 1.0
        return BodyVelocity(forward=setpoint.forward * scale, left=setpoint.left * scale,
                            up=min(max(setpoint.up, -c.max_speed_z_mps), c.max_speed_z_mps),
                            yaw_rate=min(max(setpoint.yaw_rate, -c.max_yaw_rate_rps), c.max_yaw_rate_rps))

    def state(self) -> VehicleState:
        with self._lock:
            return self._model.state()

    # ------------------------------------------------------------------ clock
    def step(self, dt: float) -> None:
        """Advance the simulation by ``dt`` seconds, in sub-steps of at most 1/physics_hz."""
        if self._thread is not None:
            raise RuntimeError("the physics thread owns the clock: call step() only before start()")
        with self._lock:
            self._model.advance(dt)

    def start(self) -> None:
        """Run the physics in real time in a daemon thread until ``close()``."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-vehicle", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1.0 / self.config.physics_hz
        deadline = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                self._model.advance(period)
            deadline += period
            lag = time.monotonic() - deadline
            if lag > 0.1:
                # Overloaded machine: let simulated time fall behind rather than spiral into catch-up steps.
                deadline = time.monotonic()
            elif lag < 0:
                self._stop.wait(-lag)
