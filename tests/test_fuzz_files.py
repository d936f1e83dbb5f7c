"""Fuzzing the files and settings a person writes: deploy profiles (shared/config.py), the services' settings as
`--set` and profile sections give them (services/cli.py), gesture maps (services/commander/mapping.py) and scenario
files (services/drone_agent/sim/scenario.py). Each refuses bad input with its own error, never another exception,
and a gesture map never maps a gesture no recogniser reports."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import example, given
from hypothesis import strategies as st
from pydantic import BaseModel

from services.cli import service_settings
from services.commander.mapping import COMMAND_NAMES, KNOWN_READINGS, GestureMap, MapError, load_map
from services.drone_agent.sim.scenario import Scenario, ScenarioError, load_scenario, parse_scenario
from services.registry import SERVICES
from shared.config import Profile, ProfileError, load_profile
from shared.messages import FlightState
from shared.vocabulary import COMMAND_GESTURES, GESTURES

# What YAML can hold, and words from the files' own vocabularies so that structure gets past the first check.
WORDS = st.sampled_from([*GESTURES, *sorted(COMMAND_NAMES), "none", "wave", "open-palm", "landed", "flying",
                         "takeoff", "hover", "forward", "drone", "bus", "services", "commands", "rejection",
                         "speed_mps", "steps", "start", "name", "gesture", "command", "distance_m", "hold_s"])
scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12) | WORDS
trees = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(WORDS | st.text(max_size=8), inner, max_size=5), max_leaves=20)
# Raw file contents: text, YAML-looking text, bytes that are no UTF-8.
contents = st.text(max_size=200) | st.binary(max_size=200) | trees.map(lambda t: yaml.safe_dump(t))
NESTED = "[" * 5000 + "]" * 5000  # PyYAML recurses once per level: a RecursionError, not a YAMLError


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz-files")


def write(folder: Path, name: str, content: str | bytes) -> Path:
    path = folder / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    return path


# ------------------------------------------------------------------ deploy profiles
@given(contents)
@example(NESTED)
@example(b"\xff\xfe\x00")
@example("drone: bad/id\n")
def test_a_deploy_profile_loads_or_is_a_profile_error(folder: Path, content: str | bytes) -> None:
    path = write(folder, "profile.yaml", content)
    try:
        profile = load_profile(path)
    except ProfileError as exc:
        assert str(path) in str(exc)
        return
    assert isinstance(profile, Profile)


def test_a_profile_that_is_a_folder_is_a_profile_error_or_not_found(folder: Path) -> None:
    with pytest.raises(FileNotFoundError, match="deploy profile not found"):
        load_profile(folder)


# ------------------------------------------------------------------ settings of every service
@given(st.sampled_from(sorted(SERVICES)), st.lists(st.tuples(WORDS | st.text(max_size=8), st.text(max_size=20)),
                                                   max_size=4), st.dictionaries(WORDS, trees, max_size=3))
@example("drone-agent", [("sim", "3"), ("sim.scenario", "x")], {})  # a value where a group of settings was
@example("commander", [("slot_s", "[")], {})  # not YAML
@example("drone-agent", [("sim.seed", "1")], {"sim": [1]})
def test_service_settings_are_a_model_or_a_value_error(service: str, sets: list[tuple[str, str]],
                                                       section: dict[str, Any]) -> None:
    args = argparse.Namespace(service=service, set=[f"{key}={value}" for key, value in sets])
    try:
        settings = service_settings(args, {service: section})
    except ValueError:  # what `skyhand` prints as "error: …" (pydantic's ValidationError is one)
        return
    assert isinstance(settings, BaseModel)


# ------------------------------------------------------------------ gesture maps
command_targets = WORDS | st.dictionaries(st.sampled_from(["landed", "flying", "taking_off", "hovering"]), WORDS,
                                          max_size=2)
maps = st.fixed_dictionaries({"commands": st.dictionaries(WORDS | st.text(max_size=8), command_targets, max_size=6)},
                             optional={"speed_mps": scalars, "vertical_speed_mps": scalars,
                                       "rejection": st.lists(WORDS, max_size=3), "extra": scalars})


def check_map(path: Path) -> GestureMap | None:
    try:
        gmap = load_map(path)
    except MapError as exc:
        assert str(path) in str(exc)
        return None
    assert set(gmap.commands) <= set(COMMAND_GESTURES), "a map that maps a gesture no recogniser reports"
    assert set(gmap.rejection) <= KNOWN_READINGS
    return gmap


@given(contents | maps.map(lambda m: yaml.safe_dump(m)))
@example(NESTED)
@example(b"\x80commands")
def test_a_gesture_map_loads_or_is_a_map_error(folder: Path, content: str | bytes) -> None:
    check_map(write(folder, "map.yaml", content))


@given(maps, st.sampled_from(list(FlightState)), st.text(max_size=12) | WORDS)
def test_a_loaded_map_gives_a_command_only_for_a_gesture_it_names(folder: Path, raw: dict, state: FlightState,
                                                                  gesture: str) -> None:
    gmap = check_map(write(folder, "map.yaml", yaml.safe_dump(raw)))
    if gmap is None:
        return
    spec = gmap.command_for(gesture, state)
    if gesture not in gmap.commands or gesture in gmap.rejection:
        assert spec is None
    else:
        assert spec is None or spec.name in COMMAND_NAMES


@pytest.mark.parametrize("gesture", ["open-palm", "wave"])
def test_a_map_naming_a_gesture_no_model_knows_is_refused_with_the_known_names(folder: Path, gesture: str) -> None:
    path = write(folder, "map.yaml", f"commands: {{{gesture}: hover, fist: land}}\n")
    with pytest.raises(MapError, match=f"unknown gesture '{gesture}'; known: open_palm, fist, thumbs_up") as info:
        load_map(path)
    assert all(name in str(info.value) for name in COMMAND_GESTURES)


def test_a_rejection_class_is_never_a_command_and_rejection_names_known_readings(folder: Path) -> None:
    with pytest.raises(MapError, match="'other' is never a command"):
        load_map(write(folder, "map.yaml", "commands: {other: land}\n"))
    with pytest.raises(MapError, match="unknown gesture 'wave' in rejection; known: "):
        load_map(write(folder, "map.yaml", "commands: {fist: land}\nrejection: [other, wave]\n"))
    assert load_map(write(folder, "map.yaml", "commands: {fist: land}\nrejection: [other, none]\n")).rejection


def test_a_gesture_map_that_cannot_be_read_is_a_map_error(folder: Path) -> None:
    with pytest.raises(MapError, match="cannot read gesture map"):
        load_map(write(folder, "map.yaml", b"\xff\xfe commands"))
    with pytest.raises(MapError, match="cannot read gesture map"):
        load_map(folder)
    with pytest.raises(MapError, match="not valid YAML"):
        load_map(write(folder, "map.yaml", NESTED))


# ------------------------------------------------------------------ scenario files
steps = st.lists(st.fixed_dictionaries({"gesture": WORDS, "command": WORDS},
                                       optional={"distance_m": scalars, "hold_s": scalars, "timeout_s": scalars,
                                                 "max_drift_m": scalars, "extra": scalars}), max_size=5)
scenarios = st.fixed_dictionaries({"name": st.text(max_size=8), "steps": steps},
                                  optional={"start": st.dictionaries(WORDS, scalars, max_size=2),
                                            "description": scalars})


@given(contents | scenarios.map(lambda s: yaml.safe_dump(s)))
@example(NESTED)
@example(b"\xc3\x28name: x")
def test_a_scenario_file_loads_or_is_a_scenario_error(folder: Path, content: str | bytes) -> None:
    path = write(folder, "scenario.yaml", content)
    try:
        scenario = load_scenario(path)
    except ScenarioError as exc:
        assert str(path) in str(exc)
        return
    assert isinstance(scenario, Scenario)
    assert all(step.gesture in GESTURES for step in scenario.steps)


@given(scenarios)
def test_a_parsed_scenario_is_flyable_or_a_scenario_error(raw: dict) -> None:
    try:
        scenario = parse_scenario(yaml.safe_dump(raw))
    except ScenarioError:
        return
    assert scenario.steps[0].command == "takeoff" or scenario.start.flying
