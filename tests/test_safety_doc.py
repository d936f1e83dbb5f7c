"""docs/safety.md's table held to the code: one row per fault code, in order; each row's detecting services are the
ones whose rules detect that code; every setting it names exists, and its default is the one the row states."""

import re
from pathlib import Path

import pytest
from pydantic import BaseModel

from services.commander.mapping import GestureMap
from services.commander.rules import DETECTED as COMMANDER_DETECTS
from services.commander.settings import CommanderSettings
from services.drone_agent.failsafes import DETECTED as AGENT_DETECTS
from services.drone_agent.settings import AgentSettings
from services.safety_monitor.main import SafetySettings
from services.safety_monitor.rules import DETECTED as MONITOR_DETECTS
from shared.safety import Fault

SAFETY_DOC = Path(__file__).resolve().parent.parent / "docs" / "safety.md"
SERVICES: dict[str, tuple[frozenset[Fault], type[BaseModel]]] = {
    "drone agent": (AGENT_DETECTS, AgentSettings),
    "safety monitor": (MONITOR_DETECTS, SafetySettings),
    "commander": (COMMANDER_DETECTS, CommanderSettings),
}
SETTING = re.compile(r"`([a-z_]+(?:\.[a-z_]+)*):?`")


def table_rows(text: str) -> list[dict[str, str]]:
    """The rows of the page's first table (the failsafe table; later tables are other things)."""
    all_lines = text.splitlines()
    start = next(i for i, line in enumerate(all_lines) if line.startswith("|"))
    end = next((i for i in range(start, len(all_lines)) if not all_lines[i].startswith("|")), len(all_lines))
    lines = all_lines[start:end]
    header = [cell.strip() for cell in lines[0].strip("|").split("|")]
    return [dict(zip(header, (cell.strip() for cell in line.strip("|").split("|")), strict=True))
            for line in lines[2:]]


ROWS = table_rows(SAFETY_DOC.read_text())


def detectors(row: dict[str, str]) -> set[str]:
    return {name for name in SERVICES if name in row["detected by"]}


def field_default(model: type[BaseModel], dotted: str) -> object:
    """The default of a dotted setting of ``model``; KeyError when there is none such."""
    node: type[BaseModel] = model
    parts = dotted.split(".")
    for i, part in enumerate(parts):
        field = node.model_fields.get(part)
        if field is None:
            raise KeyError(dotted)
        value = field.get_default(call_default_factory=True)
        if i == len(parts) - 1:
            return value
        node = type(value)
    raise KeyError(dotted)


def spellings(value: float) -> list[str]:
    """How a row may state a default: as it is (15, 0.8, 500) or, for a share, in per cent (60 %)."""
    out = [f"{value:g}"]
    if 0.0 < value < 1.0:
        out.append(f"{value * 100:g} %")
    return out


def test_one_row_per_fault_code_in_order():
    assert [row["code"].strip("`") for row in ROWS] == [fault.value for fault in Fault]
    assert [int(row["#"]) for row in ROWS] == list(range(1, len(Fault) + 1))


@pytest.mark.parametrize("service", sorted(SERVICES))
def test_each_service_detects_exactly_the_rows_that_name_it(service):
    documented = {Fault(row["code"].strip("`")) for row in ROWS if service in detectors(row)}
    assert documented == SERVICES[service][0]


@pytest.mark.parametrize("row", ROWS, ids=[row["code"].strip("`") for row in ROWS])
def test_every_setting_a_row_names_exists_with_the_default_it_states(row):
    names = [n for n in SETTING.findall(row["setting"]) if n != "null"]  # `null`: the value that turns one off
    assert names, f"row {row['#']} names no setting"
    stated = f"{row['threshold (default)']} {row['response']}"
    owners = [SERVICES[s][1] for s in sorted(detectors(row) | ({"commander"} if "commander" in row["setting"]
                                                                 else set()))]
    for name in names:
        if name == "rejection":  # the gesture map's list, not a service setting
            assert "other" in GestureMap.model_fields["rejection"].get_default(call_default_factory=True)
            continue
        defaults = []
        for model in owners:
            try:
                defaults.append(field_default(model, name))
            except KeyError:
                continue
        assert defaults, f"row {row['#']}: `{name}` is no setting of {[m.__name__ for m in owners]}"
        for value in defaults:
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            assert any(re.search(rf"(?<![\d.]){re.escape(s)}(?![\d.])", stated) for s in spellings(value)), (
                f"row {row['#']}: `{name}` defaults to {value:g}, which the row does not state")


def test_a_changed_default_is_caught():
    """The check can fail: a row that states another number than the setting's default does not pass it."""
    row = dict(next(r for r in ROWS if r["code"] == "`battery_low`"))
    row["threshold (default)"] = "≤ 25 %"
    with pytest.raises(AssertionError, match="defaults to 15"):
        test_every_setting_a_row_names_exists_with_the_default_it_states(row)
