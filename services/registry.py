"""Every service Skyhand runs, in one table: the CLI, the launcher and `skyhand status` read it from here.

A service is a package whose ``main`` module defines ``Settings`` (a pydantic model) and
``run(context, settings, stop)``; adding one is one entry below. Modules are imported only when a service runs,
so listing them (``skyhand --help``) loads no model and no MediaPipe.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel

from shared.keys import Service
from shared.service import ServiceContext

ServiceRunner = Callable[[ServiceContext, Any, threading.Event], None]


@dataclass(frozen=True)
class Flag:
    """A command-line shortcut for one setting: ``--fps 15`` is ``--set fps=15``."""

    option: str
    setting: str
    help: str
    type: Callable[[str], Any] = str
    choices: Callable[[], Sequence[str]] | None = None  # read when the parser is built

    @property
    def dest(self) -> str:
        return self.option.removeprefix("--").replace("-", "_")


@dataclass(frozen=True)
class ServiceEntry:
    service: Service
    module: str
    summary: str
    flags: tuple[Flag, ...] = field(default=())
    many_drones: bool = False  # `--drone a,b` or `--drone all` sets its `drones` setting

    @property
    def name(self) -> str:
        return self.service.value

    def settings_model(self) -> type[BaseModel]:
        return importlib.import_module(self.module).Settings  # type: ignore[no-any-return]

    def runner(self) -> ServiceRunner:
        return importlib.import_module(self.module).run  # type: ignore[no-any-return]


def _vehicles() -> Sequence[str]:
    from services.drone_agent.backends import backend_names

    return backend_names()


def _pipelines() -> Sequence[str]:
    from services.vision_worker.pipeline_config import PIPELINES

    return list(PIPELINES)


# The simulator's imagery (services/drone_agent/sim/imagery.py), named here so listing it loads no OpenCV.
IMAGERY = ("auto", "photos", "landmark-templates")

SERVICES: dict[str, ServiceEntry] = {entry.name: entry for entry in (
    ServiceEntry(Service.DRONE_AGENT, "services.drone_agent.main",
                 "beside the vehicle: publishes frames and telemetry, executes commands under the failsafes",
                 (Flag("--vehicle", "vehicle", "vehicle backend", choices=_vehicles),
                  Flag("--scenario", "sim.scenario", "sim: scenario name or file"),
                  Flag("--imagery", "sim.imagery", "sim: what the operator's hand looks like",
                       choices=lambda: IMAGERY),
                  Flag("--fps", "fps", "camera frame rate", type=float))),
    ServiceEntry(Service.VISION_WORKER, "services.vision_worker.main",
                 "on an edge machine (or onboard): frames in, gestures out; start as many as you like",
                 (Flag("--pipeline", "pipeline", "recognition pipeline", choices=_pipelines),
                  Flag("--shard", "shard", "split each drone's frames between workers (split), each drone to one "
                       "worker while it keeps up (sticky), every frame (all); auto: split for one drone, sticky for "
                       "several", choices=lambda: ("auto", "split", "sticky", "all"))),
                 many_drones=True),
    ServiceEntry(Service.COMMANDER, "services.commander.main",
                 "gestures in, at most one command per decision slot out",
                 (Flag("--slot-s", "slot_s", "decision slot length in seconds", type=float),
                  Flag("--map", "map_path", "gesture map YAML"))),
    ServiceEntry(Service.SAFETY_MONITOR, "services.safety_monitor.main",
                 "watches gestures and liveliness; its verdict overrides every command"),
)}
