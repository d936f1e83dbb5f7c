"""The user's gesture → command map, loaded from YAML and turned into Command fields."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from shared.frames import DIRECTIONS
from shared.messages import Action, FlightState
from shared.vocabulary import COMMAND_GESTURES, GESTURES, NO_HAND, NON_COMMANDS

DEFAULT_MAP = Path(__file__).with_name("gesture_map.yaml")

_ONE_SHOT: dict[str, Action] = {
    "takeoff": Action.TAKEOFF,
    "land": Action.LAND,
    "hover": Action.HOVER,
    "return_home": Action.RETURN_HOME,
}
COMMAND_NAMES = frozenset(DIRECTIONS) | frozenset(_ONE_SHOT)
# What a recogniser can report: its gestures and "no hand". A map that names anything else (a typo, `open-palm`, a
# gesture of another model such as `wave`) would silently never fire, so it is refused.
KNOWN_READINGS = frozenset(GESTURES) | {NO_HAND}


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
            if gesture in NON_COMMANDS:
                raise ValueError(f"{gesture!r} is never a command: list it under rejection")
            if gesture not in COMMAND_GESTURES:
                raise ValueError(f"unknown gesture {gesture!r}; known: {', '.join(COMMAND_GESTURES)}")
            names = target.values() if isinstance(target, dict) else [target]
            for name in names:
                if name not in COMMAND_NAMES:
                    raise ValueError(
                        f"gesture {gesture!r} maps to unknown command {name!r}; "
                        f"known: {', '.join(sorted(COMMAND_NAMES))}"
                    )
        return value

    @field_validator("rejection")
    @classmethod
    def _known_rejection(cls, value: list[str]) -> list[str]:
        for gesture in value:
            if gesture not in KNOWN_READINGS:
                known = ", ".join(sorted(KNOWN_READINGS))
                raise ValueError(f"unknown gesture {gesture!r} in rejection; known: {known}")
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
        raw = yaml.safe_load(p.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise MapError(f"gesture map not found: {p}") from exc
    except (OSError, UnicodeDecodeError) as exc:  # a folder, no permission, a binary file
        raise MapError(f"cannot read gesture map {p}: {exc}") from exc
    except (yaml.YAMLError, RecursionError) as exc:  # PyYAML recurses once per level of nesting
        raise MapError(f"gesture map {p} is not valid YAML: {exc}") from exc
    try:
        return GestureMap.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(part) for part in first["loc"])
        raise MapError(f"gesture map {p}: {where + ': ' if where else ''}{first['msg']}") from exc
