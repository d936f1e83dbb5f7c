"""Vehicle backends by name: ``AgentSettings.vehicle`` picks one. Modules are imported only when chosen."""

from __future__ import annotations

# name → the module that builds it
BACKENDS: dict[str, str] = {
    "sim": "services.drone_agent.sim.world",
}


def backend_names() -> list[str]:
    return sorted(BACKENDS)
