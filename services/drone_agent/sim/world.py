"""One simulated flight: the vehicle, the operator flying a scenario, and the camera that films them.

Something calls ``world.tick(now)`` regularly (every frame is enough) so the operator reacts to the drone. Two ways
to run it:

* real time: ``world.vehicle.start()`` runs the physics thread; call ``tick(time.monotonic())`` from your loop (the
  drone agent does, through :class:`~services.drone_agent.sim.backend.SimBackend`);
* deterministic: ``world.step(dt)`` advances the physics and ticks the operator on simulated time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from services.drone_agent.sim.camera import SimCamera, SimCameraConfig
from services.drone_agent.sim.imagery import (
    Display,
    ImageryMode,
    LandmarkTemplates,
    PhotoLibrary,
    default_data_dir,
    resolve_imagery,
)
from services.drone_agent.sim.operator import OperatorConfig, ScenarioOperator, ScenarioProgress
from services.drone_agent.sim.scenario import Scenario, load_scenario
from services.drone_agent.sim.vehicle import SimVehicle, SimVehicleConfig
from services.drone_agent.vehicle import VehicleState


class SimWorld:
    def __init__(self, scenario: Scenario, vehicle: SimVehicle, camera: SimCamera,
                 operator: ScenarioOperator) -> None:
        self.scenario = scenario
        self.vehicle = vehicle
        self.camera = camera
        self.operator = operator
        self._step_seen: int | None = None
        # A step's injected telemetry loss (physics time): when it begins and ends, and the last state reported.
        self._loss: tuple[float, float] | None = None
        self._frozen: VehicleState | None = None

    @property
    def imagery(self) -> ImageryMode:
        return self.camera.imagery

    @property
    def progress(self) -> ScenarioProgress:
        return self.operator.progress

    @classmethod
    def from_scenario(
        cls,
        path_or_name: str | Path | Scenario,
        data_dir: str | Path | None = None,
        fps: float = 30.0,
        seed: int = 0,
        imagery: str = "auto",
        *,
        vehicle_config: SimVehicleConfig | None = None,
        camera_config: SimCameraConfig | None = None,
        operator_config: OperatorConfig | None = None,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> SimWorld:
        """A world for a scenario (a file, a name in ``services/demo/scenarios/``, or a parsed one).

        ``data_dir`` defaults to ``$SKYHAND_DATA`` (else ``../shared/data``); ``imagery`` is ``auto``
        (photos when that folder has them), ``photos`` (insist) or ``landmark-templates``. The vehicle
        starts at the scenario's home, on the ground or (``start.flying``) hovering, with ``seed`` (overriding
        ``vehicle_config.seed``).
        """
        scenario = path_or_name if isinstance(path_or_name, Scenario) else load_scenario(path_or_name)
        data = Path(data_dir) if data_dir is not None else default_data_dir()
        mode = resolve_imagery(data, imagery)
        base = vehicle_config or SimVehicleConfig()
        # Re-validated rather than model_copy(update=...), which would let a bad fps or seed through.
        vehicle = SimVehicle(SimVehicleConfig.model_validate(
            {**base.model_dump(), "home_m": scenario.home_m, "seed": seed,
             "start_flying": scenario.start.flying}))
        cam_base = camera_config or SimCameraConfig()
        cam_cfg = SimCameraConfig.model_validate({**cam_base.model_dump(), "fps": fps})
        camera = SimCamera(
            vehicle.state,
            photos=PhotoLibrary(data, seed=seed) if mode == "photos" else None,
            templates=None if mode == "photos" else LandmarkTemplates.load(),
            config=cam_cfg, seed=seed, clock_ns=clock_ns,
        )
        op_cfg = operator_config or OperatorConfig(camera=cam_cfg.camera)
        operator = ScenarioOperator(scenario, op_cfg)
        return cls(scenario, vehicle, camera, operator)

    def tick(self, now: float) -> Display:
        """Let the operator react to the drone's true state at time ``now`` (seconds, any monotonic base)."""
        truth = self.vehicle.state()
        display = self.operator.update(now, truth)
        self.camera.set_display(display)
        if display.step_index is not None and display.step_index != self._step_seen:
            self._step_seen = display.step_index
            loss = self.scenario.steps[display.step_index].telemetry_lost
            if loss is not None:
                begin = truth.time_s + loss.after_s
                self._loss = (begin, begin + loss.for_s)
        return display

    def reported_state(self) -> VehicleState:
        """The state as the vehicle reports it: the truth, except during a step's injected telemetry loss, when it
        is the last report before the loss, aged."""
        truth = self.vehicle.state()
        loss = self._loss
        if loss is None or truth.time_s < loss[0]:
            return truth
        if truth.time_s >= loss[1]:
            self._loss = self._frozen = None
            return truth
        frozen = self._frozen
        if frozen is None:
            self._frozen = frozen = truth
        return frozen.model_copy(update={"time_s": truth.time_s, "state_age_s": truth.time_s - frozen.time_s})

    def step(self, dt: float) -> Display:
        """Deterministic mode: advance the physics by ``dt``, then tick on simulated time."""
        self.vehicle.step(dt)
        return self.tick(self.vehicle.state().time_s)
