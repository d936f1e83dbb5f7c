"""The simulated world behind a vehicle emulator: the simulator's physics, operator and camera, run in real time.

An emulator (``skyhand emulate tello|mavlink``) speaks a real vehicle's wire protocol and flies this world: its
flight commands go to :attr:`EmulatedWorld.vehicle` (thread-safe), its video is :meth:`EmulatedWorld.wait_image`'s
newest camera image, its telemetry is ``vehicle.state()``. The world's ground truth (the scenario's progress and
where the drone truly is) can go out on the bus (``sim/scenario``) for a demo or a recorder to score the flight;
it never reaches the drone agent, which knows only what the wire protocol tells it.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.sim.camera import SimCamera
from services.drone_agent.sim.physics import SimVehicleConfig
from services.drone_agent.sim.vehicle import SimVehicle
from services.drone_agent.sim.world import SimWorld
from services.drone_agent.vehicle import CameraImage
from shared.messages import ScenarioStatus

log = logging.getLogger("skyhand.emulator")


class WorldSettings(BaseModel):
    """What every emulator flies: the simulator's scenario, imagery and seed, its camera rate and battery."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    scenario: str = "square"
    imagery: Literal["auto", "photos", "landmark-templates"] = "auto"
    seed: int = 0
    fps: float = Field(30.0, gt=0, le=60)
    battery_start_pct: float = Field(100.0, ge=0, le=100)


class EmulatedWorld:
    """A :class:`SimWorld` in real time: the physics on the vehicle's thread, the operator and camera on another at
    ``fps``, keeping only the newest image (a live camera does not queue)."""

    def __init__(self, settings: WorldSettings, **vehicle_changes: Any) -> None:
        """``vehicle_changes`` are :class:`SimVehicleConfig` fields the emulated vehicle differs in (a real Tello
        does not turn to face its operator by itself: ``face_operator=False``)."""
        self.settings = settings
        config = SimVehicleConfig.model_validate({**SimVehicleConfig().model_dump(),
                                                  "battery_start_pct": settings.battery_start_pct,
                                                  **vehicle_changes})
        self.world = SimWorld.from_scenario(settings.scenario, fps=settings.fps, seed=settings.seed,
                                            imagery=settings.imagery, vehicle_config=config)
        self._image: CameraImage | None = None
        self._image_seq = 0
        self._new_image = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def vehicle(self) -> SimVehicle:
        return self.world.vehicle

    @property
    def camera(self) -> SimCamera:
        return self.world.camera

    @property
    def telemetry_lost(self) -> bool:
        """Whether a scenario step's injected telemetry loss runs: the emulator then sends no state of the vehicle."""
        return self.world.reported_state().state_age_s > 0.0

    def start(self) -> None:
        if self._thread is not None:
            return
        self.world.vehicle.start()
        self._thread = threading.Thread(target=self._film, name="emulator-camera", daemon=True)
        self._thread.start()
        log.info("emulated world: scenario %s, %s imagery, %.0f fps", self.world.scenario.name, self.world.imagery,
                 self.settings.fps)

    def close(self) -> None:
        self._stop.set()
        with self._new_image:
            self._new_image.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self.world.vehicle.close()

    def wait_image(self, after_seq: int, timeout_s: float) -> tuple[int, CameraImage] | None:
        """The newest image once it is newer than ``after_seq`` (its number, and the image), or None after
        ``timeout_s`` or at close. Images taken while nobody asked are skipped, never queued."""
        deadline = time.monotonic() + timeout_s
        with self._new_image:
            while self._image_seq <= after_seq or self._image is None:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set():
                    return None
                self._new_image.wait(left)
            return self._image_seq, self._image

    def status(self, stamp_ns: int) -> ScenarioStatus:
        """The scenario's progress and the drone's true position, as the bus's ``sim/scenario`` carries them."""
        progress = self.world.progress
        position = self.world.vehicle.state().position_m
        return ScenarioStatus(stamp_ns=stamp_ns, scenario=self.world.scenario.name, step=progress.step_index,
                              done=progress.done, failed=progress.reason if progress.failed else None,
                              imagery=self.world.imagery, true_position_m=position)

    def _film(self) -> None:
        period = 1.0 / self.settings.fps
        while not self._stop.is_set():
            started = time.monotonic()
            self.world.tick(started)
            image = self.world.camera.read()
            if image is not None:
                with self._new_image:
                    self._image, self._image_seq = image, self._image_seq + 1
                    self._new_image.notify_all()
            self._stop.wait(max(0.0, period / 2 - (time.monotonic() - started)))
