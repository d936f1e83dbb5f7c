import pytest

from shared import keys
from shared.keys import KeyGrammarError, Service, Topic


def test_topics():
    assert keys.topic("sky1", Topic.CAMERA) == "skyhand/v1/sky1/camera/jpeg"
    assert keys.topic("sky1", Topic.COMMAND_ACK) == "skyhand/v1/sky1/cmd/ack"
    assert keys.alive("sky1", Service.VISION_WORKER, "edge-a-12") == "skyhand/v1/sky1/alive/vision-worker/edge-a-12"
    assert keys.alive("sky1", Service.COMMANDER, "c", "17-ab") == "skyhand/v1/sky1/alive/commander/c/17-ab"
    assert keys.alive_pattern("sky1", Service.COMMANDER) == "skyhand/v1/sky1/alive/commander/**"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "with space", "$x", "-lead", "x" * 65])
def test_bad_ids_are_refused(bad):
    with pytest.raises(KeyGrammarError):
        keys.topic(bad, Topic.TELEMETRY)


def test_parse_round_trip():
    for which in Topic:
        parsed = keys.parse(keys.topic("d-2", which))
        assert (parsed.drone, parsed.topic) == ("d-2", which)
    parsed = keys.parse(keys.alive("d", Service.SAFETY_MONITOR, "s1"))
    assert (parsed.service, parsed.instance, parsed.mark, parsed.topic) == (Service.SAFETY_MONITOR, "s1", None, None)
    parsed = keys.parse(keys.alive("d", Service.SAFETY_MONITOR, "s1", "1766-9f3a"))
    assert (parsed.service, parsed.instance, parsed.mark) == (Service.SAFETY_MONITOR, "s1", "1766-9f3a")


@pytest.mark.parametrize("bad", ["other/v1/d/cmd", "skyhand/v1/d/nope", "skyhand/v1/d/alive/ghost/x",
                                 "skyhand/v1/d/alive/commander/c/m/extra", "skyhand/v1/d/alive/commander/c/*"])
def test_parse_rejects(bad):
    with pytest.raises(KeyGrammarError):
        keys.parse(bad)


def test_the_architecture_doc_lists_every_key_and_the_cli_every_command():
    """docs/architecture.md's key-space table names every topic, and the README or a page of docs/ every `skyhand`
    subcommand: a key or command added without its docs fails here."""
    from pathlib import Path

    from services.cli import parser
    from shared.keys import ROOT, Topic

    docs = Path(__file__).resolve().parent.parent / "docs"
    architecture = (docs / "architecture.md").read_text()
    for topic in Topic:
        assert f"`{ROOT}/<drone>/{topic.value}`" in architecture, topic
    assert f"`{ROOT}/<drone>/alive/<service>/<instance>/<mark>`" in architecture
    usage = "".join(page.read_text() for page in (docs.parent / "README.md", *sorted(docs.glob("*.md"))))
    commands = next(a for a in parser()._actions if a.dest == "command").choices  # the subparsers
    for name in commands:
        assert f"skyhand {name}" in usage, name
