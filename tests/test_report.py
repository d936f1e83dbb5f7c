from services.demo.report import Recording, collapse, false_actions, path_deviation_cm, percentiles, stage_latencies
from shared.messages import ActionResult, CommandAck, ScenarioStatus


def tel(t_ns: int, step: int) -> ScenarioStatus:
    return ScenarioStatus(drone="d", stamp_ns=t_ns, scenario="s", step=step)


def ack(name: str, stamp_ns: int, accepted: bool = True) -> CommandAck:
    return CommandAck(drone="d", seq=0, stamp_ns=stamp_ns, command_seq=0, command_sender="c", name=name,
                      result=ActionResult.ACCEPTED if accepted else ActionResult.DENIED_STATE,
                      command_publish_ns=stamp_ns, received_ns=stamp_ns + 5)


def test_collapse_ignores_pauses_and_repeats():
    assert collapse(["takeoff", "hover", "forward", "forward", "hold", "hover", "forward", "land"]) == [
        "takeoff", "forward", "land"]


def test_the_commanders_approach_is_its_own_move_neither_a_command_nor_a_false_action_nor_a_latency():
    telemetry = [tel(0, 0), tel(130, 1)]
    acks = [ack("approach", 10), ack("approach", 40), ack("hold", 60), ack("back", 120), ack("land", 150)]
    assert collapse([a.name for a in acks]) == ["back", "land"]
    assert false_actions(acks, telemetry, ["back", "land"]) == []
    late = ack("approach", 0).model_copy(update={"received_ns": 10**12})  # stamped when sent: no frame voted
    e2e = stage_latencies(Recording(acks=[*acks, late]))["end_to_end"]
    assert e2e["n"] == 3 and e2e["p99"] < 1.0


def test_false_actions_judge_each_command_by_the_step_being_shown():
    telemetry = [tel(0, 0), tel(100, 1), tel(200, 2)]
    steps = ["takeoff", "forward", "land"]
    acks = [ack("takeoff", 50), ack("forward", 150), ack("forward", 199), ack("hover", 120), ack("up", 160),
            ack("land", 250), ack("left", 260, accepted=False)]
    assert false_actions(acks, telemetry, steps) == [{"command": "up", "step": 1, "intended": "forward"}]


def test_path_deviation_measures_distance_to_the_planned_polyline():
    planned = [(0, 0, 0), (0, 0, 1), (1, 0, 1)]
    flown = [(0, 0, 0.5), (0.5, 0.1, 1.0), (1.0, 0.0, 1.2)]
    dev = path_deviation_cm(flown, planned)
    assert dev["max"] == 20.0 and dev["mean"] == 10.0 and dev["samples"] == 3


def test_percentiles():
    row = percentiles(list(range(1, 101)))
    assert row["p50"] == 50.5 and 99 <= row["p99"] <= 100 and row["n"] == 100


def test_demo_refuses_an_unknown_scenario_before_starting_any_service(tmp_path, capsys):
    import json

    from services.cli import main

    report = tmp_path / "report.json"
    code = main(["demo", "--scenario", "no-such-scenario", "--out", str(tmp_path / "out"), "--json", str(report)])
    assert code == 2
    assert "scenario 'no-such-scenario' not found" in capsys.readouterr().err
    assert json.loads(report.read_text())["completed"] is False
    assert not (tmp_path / "out" / "logs").exists()
