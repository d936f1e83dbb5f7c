import pytest

from services.cli import main


@pytest.mark.parametrize("argv, message", [
    (["run", "commander", "--slot-s", "0.01"], "setting slot_s: Input should be greater than 0.05"),
    (["run", "drone-agent", "--set", "executor.geofence.radius_mm=30"], "setting executor.geofence.radius_mm"),
    (["run", "commander", "--drone", "bad/id"], "invalid drone id 'bad/id'"),
    (["run", "commander", "--set", "novalue"], "--set expects KEY=VALUE"),
    (["run", "commander", "--profile", "missing.yaml"], "deploy profile not found"),
])
def test_bad_settings_stop_with_a_clear_message(argv, message, capsys):
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_profiles_in_deploy_are_valid():
    from pathlib import Path

    from shared.config import load_profile

    for path in sorted((Path(__file__).resolve().parent.parent / "deploy").glob("*.yaml")):
        profile = load_profile(path)
        assert profile.drone == "sky1"
