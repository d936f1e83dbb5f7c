"""Vehicle backends by name: ``AgentSettings.vehicle`` picks one, its sub-section of the settings configures it.

A backend is a module that defines ``BACKEND = Backend(config=ItsConfig, create=its_factory)``; adding one is that
module and one line in :data:`BACKENDS`. Modules are imported only when chosen, so listing the names (the CLI's
``--vehicle`` choices) loads no SDK.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from pydantic import BaseModel

from services.drone_agent.vehicle import Vehicle

C = TypeVar("C", bound=BaseModel)


@dataclass(frozen=True)
class Backend(Generic[C]):
    """A backend's config class (its settings sub-section) and the factory that makes the vehicle from it and the
    agent's camera frame rate. The vehicle is made unconnected: the agent connects it once the bus is up."""

    config: type[C]
    create: Callable[[C, float], Vehicle]


# name → the module that defines its BACKEND (or, for one registered at run time, the backend itself)
BACKENDS: dict[str, str | Backend[Any]] = {
    "sim": "services.drone_agent.sim.backend",
    "tello": "services.drone_agent.tello.backend",
    "mavlink": "services.drone_agent.mavlink.backend",
}


class UnknownBackend(ValueError):
    pass


def backend_names() -> list[str]:
    return sorted(BACKENDS)


def register(name: str, backend: str | Backend[Any]) -> None:
    """Adds a backend under ``name``: a module path (imported when chosen) or the backend itself."""
    BACKENDS[name] = backend


def load_backend(name: str) -> Backend[Any]:
    entry = BACKENDS.get(name)
    if entry is None:
        raise UnknownBackend(f"unknown vehicle {name!r}: choose one of {', '.join(backend_names())}")
    if isinstance(entry, Backend):
        return entry
    backend = importlib.import_module(entry).BACKEND
    if not isinstance(backend, Backend):
        raise TypeError(f"{entry}.BACKEND is not a Backend")
    return backend
