"""Scenario files: what the simulated operator asks the drone to do, step by step.

```yaml
name: short-hop
description: take off, forward 1 m, land
start: {distance_m: 2.0}     # drone home on the ground at (d, 0, 0), in front of the operator
steps:
  - {gesture: thumbs_up, command: takeoff}
  - {gesture: victory, command: forward, distance_m: 1.0}
  - {gesture: open_palm, command: hover, hold_s: 2.0}
  - {gesture: fist, command: land}
```

Commands are in the operator's frame (see :mod:`services.drone_agent.vehicle`): forward = +x (away from the
operator), back = -x, left = +y, right = -y, up/down = ±z, each ``distance_m``; takeoff; land; hover for
``hold_s``. A step may set ``timeout_s``, a hover step ``max_drift_m``; any step
``telemetry_lost: {after_s: 1, for_s: 2}``, a fault to inject: ``after_s`` into the step the vehicle's reports of
its state stop for ``for_s``, while the simulated drone itself flies on. ``gesture`` is what the operator shows for
it (any gesture of :data:`shared.vocabulary.GESTURES`, so a hover step showing ``other`` with ``max_drift_m``
checks that a non-command moves nothing).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from shared.frames import DIRECTIONS
from shared.vocabulary import GESTURES

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "demo" / "scenarios"

Command = Literal["takeoff", "land", "hover", "forward", "back", "left", "right", "up", "down"]
MOVES = DIRECTIONS


class ScenarioError(ValueError):
    """A scenario file that cannot be flown; the message names the file and the step."""


class Start(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    distance_m: float = Field(2.0, gt=0.0, le=20.0)
    # Already in the air there, at take-off altitude, as a drone that drifted out of its operator's reach is: the
    # first step then needs no takeoff.
    flying: bool = False


class TelemetryLoss(BaseModel):
    """The vehicle's reports stop ``after_s`` into a step, for ``for_s`` (the drone flies on unseen)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    after_s: float = Field(0.0, ge=0.0, le=600.0)
    for_s: float = Field(gt=0.0, le=600.0)


class Step(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    gesture: str
    command: Command
    distance_m: float | None = Field(None, gt=0.0, le=20.0)
    hold_s: float | None = Field(None, gt=0.0, le=600.0)
    timeout_s: float | None = Field(None, gt=0.0)
    # Hover only: the step fails if the drone strays farther than this from where the step began, so a
    # scenario can check that a gesture (``other``, say) moves nothing.
    max_drift_m: float | None = Field(None, gt=0.0)
    telemetry_lost: TelemetryLoss | None = None

    @field_validator("gesture")
    @classmethod
    def _known_gesture(cls, value: str) -> str:
        if value not in GESTURES:
            raise ValueError(f"unknown gesture {value!r}; known: {', '.join(GESTURES)}")
        return value

    @model_validator(mode="after")
    def _arguments(self) -> Step:
        if self.command in MOVES:
            if self.distance_m is None:
                raise ValueError(f"{self.command} needs distance_m (metres, > 0)")
            if self.hold_s is not None:
                raise ValueError(f"{self.command} takes distance_m, not hold_s")
        elif self.command == "hover":
            if self.hold_s is None:
                raise ValueError("hover needs hold_s (seconds, > 0)")
            if self.distance_m is not None:
                raise ValueError("hover takes hold_s, not distance_m")
        elif self.distance_m is not None or self.hold_s is not None:
            raise ValueError(f"{self.command} takes neither distance_m nor hold_s")
        if self.max_drift_m is not None and self.command != "hover":
            raise ValueError(f"max_drift_m is for hover steps, not {self.command}")
        return self

    @property
    def axis(self) -> tuple[float, float, float] | None:
        """Unit vector of a move in the world (= operator) frame; None for takeoff, land, hover."""
        return MOVES.get(self.command)

    def describe(self) -> str:
        if self.command in MOVES:
            return f"{self.command} {self.distance_m:g} m ({self.gesture})"
        if self.command == "hover":
            return f"hover {self.hold_s:g} s ({self.gesture})"
        return f"{self.command} ({self.gesture})"


class Scenario(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1)
    description: str = ""
    start: Start = Field(default_factory=Start)
    steps: list[Step] = Field(min_length=1)

    @model_validator(mode="after")
    def _flyable(self) -> Scenario:
        # Walk the flight state: catches "forward while landed" and "takeoff twice" before anything flies.
        flying = self.start.flying
        for i, step in enumerate(self.steps):
            if step.command == "takeoff":
                if flying:
                    raise ValueError(f"steps[{i}]: takeoff while already flying (after a takeoff step)")
                flying = True
            elif not flying:
                raise ValueError(f"steps[{i}]: {step.command} while landed: add a takeoff step before it")
            elif step.command == "land":
                flying = False
        return self

    @property
    def home_m(self) -> tuple[float, float, float]:
        return (self.start.distance_m, 0.0, 0.0)


def _format_errors(source: str, exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"]).lstrip(".")
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"  {loc or '(top level)'}: {msg}")
    return f"{source}: invalid scenario\n" + "\n".join(lines)


def available_scenarios(directory: Path = SCENARIO_DIR) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.yaml"))


def resolve_scenario_path(path_or_name: str | Path, directory: Path = SCENARIO_DIR) -> Path:
    """A path to an existing file, or the name of one in ``services/demo/scenarios/``."""
    p = Path(path_or_name)
    if p.is_file():
        return p
    named = directory / f"{path_or_name}.yaml"
    if named.is_file():
        return named
    raise ScenarioError(f"scenario {str(path_or_name)!r} not found: not a file, and not one of "
                        f"{', '.join(available_scenarios(directory)) or '(none)'} in {directory}")


def parse_scenario(text: str, source: str = "<scenario>") -> Scenario:
    try:
        raw = yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError) as exc:  # PyYAML recurses once per level of nesting
        raise ScenarioError(f"{source}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise ScenarioError(f"{source}: a scenario is a mapping with name, start and steps")
    try:
        return Scenario.model_validate(raw)
    except ValidationError as exc:
        raise ScenarioError(_format_errors(source, exc)) from exc


def load_scenario(path_or_name: str | Path) -> Scenario:
    path = resolve_scenario_path(path_or_name)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from exc
    return parse_scenario(text, source=str(path))


def planned_waypoints(scenario: Scenario, home: tuple[float, float, float] | None = None,
                      takeoff_altitude: float = 1.0) -> list[tuple[float, float, float]]:
    """The nominal path: ``home`` first (``takeoff_altitude`` above it when the scenario starts flying), then where
    the drone should be after each step (so entry i + 1 belongs to step i). Raises :class:`ScenarioError` if the
    plan would go below the ground."""
    x, y, z = home if home is not None else scenario.home_m
    if scenario.start.flying:
        z += takeoff_altitude
    points = [(x, y, z)]
    for i, step in enumerate(scenario.steps):
        if step.command == "takeoff":
            z = z + takeoff_altitude
        elif step.command == "land":
            z = 0.0
        elif step.axis is not None:
            assert step.distance_m is not None
            ax, ay, az = step.axis
            x, y, z = x + ax * step.distance_m, y + ay * step.distance_m, z + az * step.distance_m
            if z < 0.0:
                raise ScenarioError(f"{scenario.name}: steps[{i}] {step.describe()} goes below the ground "
                                    f"(z = {z:.2f} m)")
        points.append((x, y, z))
    return points
