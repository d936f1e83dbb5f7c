"""The drone agent's settings: the agent's own, and the chosen vehicle backend's in a sub-section named after it.

``vehicle: sim`` with ``sim: {scenario: square, imagery: auto, seed: 0}``; the sub-section is validated by the
backend's config class (services/drone_agent/backends). Sections of other backends may stay in a profile; they are
read only when their backend is chosen.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic_core import ErrorDetails, InitErrorDetails, PydanticCustomError

from services.drone_agent.backends import Backend, backend_names, load_backend
from services.drone_agent.executor import ExecutorSettings
from services.drone_agent.offload import OffloadSettings


class AgentSettings(BaseModel):
    # Extra keys are the backends' sub-sections; the validator below refuses any other.
    model_config = ConfigDict(extra="allow")

    vehicle: str = "sim"
    fps: float = Field(30.0, gt=0, le=60)
    jpeg_quality: int = Field(80, ge=30, le=100)
    telemetry_hz: float = Field(10.0, gt=0, le=100)
    # Stopped (Ctrl-C, SIGTERM) with the drone in the air: land it first, for up to this long; a second stop, or 0
    # here, leaves it flying (its own failsafes then: a Tello lands after 15 s, PX4 on offboard loss, ArduCopter holds).
    land_on_stop_s: float = Field(30.0, ge=0)
    executor: ExecutorSettings = Field(default_factory=ExecutorSettings)
    # The stream follows the uplink and recognition moves on board when the edge's results come late: never above
    # fps and jpeg_quality (docs/architecture.md, "Offloading that follows the link").
    offload: OffloadSettings = Field(default_factory=OffloadSettings)

    @field_validator("vehicle")
    @classmethod
    def _known_vehicle(cls, name: str) -> str:
        load_backend(name)
        return name

    @model_validator(mode="after")
    def _backend_section(self) -> AgentSettings:
        backend = load_backend(self.vehicle)
        sections = self.__pydantic_extra__
        assert sections is not None  # extra="allow" keeps them here
        strays = sorted(set(sections) - set(backend_names()))
        if strays:
            raise ValidationError.from_exception_data(type(self).__name__, [
                self._stray(key, sections[key], backend.config) for key in strays])
        raw = sections.get(self.vehicle)
        if isinstance(raw, BaseModel):
            raw = raw.model_dump()
        try:
            sections[self.vehicle] = backend.config.model_validate(raw if raw is not None else {})
        except ValidationError as exc:  # the same errors, located under the section
            raise ValidationError.from_exception_data(type(self).__name__, [
                _located(self.vehicle, error) for error in exc.errors(include_url=False)]) from None
        return self

    def _stray(self, key: str, value: object, config: type[BaseModel]) -> InitErrorDetails:
        hint = f"; did you mean {self.vehicle}.{key}?" if key in config.model_fields else ""
        message = f"not a drone-agent setting, nor a vehicle backend's section ({', '.join(backend_names())}){hint}"
        return InitErrorDetails(type=PydanticCustomError("unknown_setting", message), loc=(key,), input=value)

    @property
    def backend(self) -> Backend[Any]:
        return load_backend(self.vehicle)

    @property
    def backend_config(self) -> BaseModel:
        """The chosen backend's settings, validated by its config class."""
        config = (self.__pydantic_extra__ or {})[self.vehicle]
        assert isinstance(config, BaseModel)
        return config


def _located(section: str, error: ErrorDetails) -> InitErrorDetails:
    located = InitErrorDetails(type=error["type"], loc=(section, *error["loc"]), input=error["input"])
    if "ctx" in error:
        located["ctx"] = error["ctx"]
    return located
