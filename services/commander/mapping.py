"""The user's gesture → command map, loaded from YAML and turned into Command fields."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from shared.frames import DIRECTIONS
from shared.messages import Action, FlightState
from shared.vocabulary import NON_COMMANDS

DEFAULT_MAP = Path(__file__).with_name("gesture_map.yaml")

_ONE_SHOT: dict[str, Action] = {
    "takeoff": Action.TAKEOFF,
    "land": Action.LAND,
    "hover": Action.HOVER,
    "return_home": Action.RETURN_HOME,
}
COMMAND_NAMES = frozenset(DIRECTIONS) | frozenset(_ONE_SHOT)


class MapError(ValueError):
    pass


class CommandSpec(BaseModel):
    model_config = ConfigDict(frozen=True)

    name: str
    action: Action
    velocity_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def is_move(self) -> bool:
        return self.action is Action.MOVE

    @property
    def is_one_shot(self) -> bool:
        """Take-off and landing fire once per showing of the gesture, not once per slot."""
        return self.action in (Action.TAKEOFF, Action.LAND, Action.RETURN_HOME)


class GestureMap(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    speed_mps: float = Field(0.5, gt=0, le=5)
    vertical_speed_mps: float = Field(0.4, gt=0, le=3)
    commands: dict[str, str | dict[FlightState, str]]
    rejection: list[str] = Field(default_factory=lambda: sorted(NON_COMMANDS))

    @field_validator("commands")
    @classmethod
    def _known_commands(cls, value: dict) -> dict:
        for gesture, target in value.items():
            names = target.values() if isinstance(target, dict) else [target]
            for name in names:
                if name not in COMMAND_NAMES:
                    raise ValueError(
                        f"gesture {gesture!r} maps to unknown command {name!r}; "
                        f"known: {', '.join(sorted(COMMAND_NAMES))}"
                    )
        return value

    def command_for(self, gesture: str, flight_state: FlightState) -> CommandSpec | None:
        """The command a decided gesture means now, or None (rejection, unmapped, or not in this state)."""
        if gesture in self.rejection:
            return None
        target = self.commands.get(gesture)
        if isinstance(target, dict):
            airborne = flight_state is not FlightState.LANDED
            target = target.get(flight_state) or target.get(FlightState.FLYING if airborne else FlightState.LANDED)
        if target is None:
            return None
        return self.spec(target)

    def spec(self, name: str) -> CommandSpec:
        if name in _ONE_SHOT:
            return CommandSpec(name=name, action=_ONE_SHOT[name])
        direction = DIRECTIONS[name]
        speed = self.vertical_speed_mps if direction[2] else self.speed_mps
        return CommandSpec(name=name, action=Action.MOVE,
                           velocity_mps=(direction[0] * speed, direction[1] * speed, direction[2] * speed))


def load_map(path: str | Path | None = None) -> GestureMap:
    p = Path(path) if path else DEFAULT_MAP
    try:
        raw = yaml.safe_load(p.read_text())
    except FileNotFoundError as exc:
        raise MapError(f"gesture map not found: {p}") from exc
    except yaml.YAMLError as exc:
        raise MapError(f"gesture map {p} is not valid YAML: {exc}") from exc
    try:
        return GestureMap.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise MapError(f"gesture map {p}: {where + ': ' if where else ''}{first['msg']}") from exc
