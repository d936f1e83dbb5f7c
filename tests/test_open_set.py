"""The open-set protocol (offline/openset.py) on a tiny synthetic set with a nearest-neighbour model (pure numpy,
no training extra, no shared data), and the rejection rules (offline/rejection.py)."""

from __future__ import annotations

import numpy as np
import pytest
from landmark_rows import OPEN_PALM_ROW, POINT_LEFT_ROW

from offline import openset as O
from offline import rejection as R
from offline import shape_model as S
from services.vision_worker import features as F


def row(text: str) -> np.ndarray:
    return np.array([float(v) for v in text.split(",")], dtype=np.float64)


PALM, POINT = row(OPEN_PALM_ROW), row(POINT_LEFT_ROW)


def folded(kz: np.ndarray, chain: tuple[int, ...]) -> np.ndarray:
    """The row with one finger's joints pulled onto its knuckle (that finger folded)."""
    p = kz.reshape(21, 2).copy()
    p[list(chain[1:])] = p[chain[0]] * 0.9
    return p.reshape(-1)


class Nearest:
    """A shape model that reads the shape of the nearest training row (raw kz42); its 'hidden layer' is kz42."""

    def __init__(self, feat: np.ndarray, shape: np.ndarray) -> None:
        self.rows = {int(k): feat[shape == k, : F.N_FEATURES] for k in np.unique(shape)}

    def logits(self, feat: np.ndarray) -> np.ndarray:
        out = np.full((len(feat), len(S.SHAPES)), -1e3)
        x = feat[:, : F.N_FEATURES]
        for k, r in self.rows.items():
            out[:, k] = -50.0 * ((x[:, None, :] - r[None]) ** 2).sum(axis=2).min(axis=1)
        return out

    def hidden(self, feat: np.ndarray) -> np.ndarray:
        return feat[:, : F.N_FEATURES].astype(np.float32)


def centroid_fit(feat: np.ndarray, shape: np.ndarray, needs_depth: np.ndarray, seed: int) -> O.Model:
    return Nearest(feat, shape)


def tiny_set(rng: np.random.Generator) -> O.OpenSetData:
    """Palms and left pointers (commands) of 4 recorders, two non-command shapes: `near` (a palm with the index
    and middle finger folded, close to the palm) and `far` (a pointer with the index and middle pulled in)."""
    parts = []
    near = folded(folded(PALM, (5, 6, 7, 8)), (9, 10, 11, 12))
    far = folded(folded(POINT, (5, 6, 7, 8)), (9, 10, 11, 12))
    for base, shape, label, key in ((PALM, "palm", "open_palm", ""), (POINT, "point", "point_left_user", ""),
                                    (near, "other", "other", "near"), (far, "other", "other", "far")):
        for g in range(4):
            x = base + rng.normal(0, 0.01, (10, 42))
            parts.append((F.pad_to_input(F.normalize_kz42(x)), shape, label, key, g))
    # Held-out photos: in no fold, never trained on, read by the final model.
    parts.append((F.pad_to_input(F.normalize_kz42(PALM + rng.normal(0, 0.01, (6, 42)))), "palm", "open_palm", "", -1))
    feat = np.concatenate([p[0] for p in parts])
    n = len(feat)
    rep = [len(p[0]) for p in parts]
    held = np.repeat([p[4] == -1 for p in parts], rep)
    return O.OpenSetData(
        feat=feat, shape=np.repeat([S.SHAPES.index(p[1]) for p in parts], rep),
        label=np.repeat([p[2] for p in parts], rep), key=np.repeat([p[3] for p in parts], rep),
        fold=np.repeat([p[4] if p[4] < 0 else p[4] % 2 for p in parts], rep), trainable=~held,
        source=np.where(held, "photo_heldout", "csv"), needs_depth=np.zeros(n, dtype=bool))


def test_plan_leaves_each_shape_out_of_its_own_fit_and_scores_only_it() -> None:
    data = tiny_set(np.random.default_rng(0))
    fits = dict((n, (tr, te)) for n, tr, te in O.plan(data, [0, 1], ["far", "near"]))
    assert list(fits) == ["fold0", "fold1", "shape:far", "shape:near", "final"]
    tr, te = fits["shape:near"]
    assert not (data.key[tr] == "near").any() and (data.key[te] == "near").all()
    assert len(te) == (data.key == "near").sum() and (data.key[tr] == "far").any()
    tr, te = fits["fold1"]
    assert set(data.fold[tr].tolist()) == {0} and set(data.fold[te].tolist()) == {1}


def test_a_shape_left_out_of_training_becomes_a_command_and_the_table_says_so() -> None:
    data = tiny_set(np.random.default_rng(1))
    fits = O.run_fits(data, centroid_fit, [0, 1], ["far", "near"])
    rep = O.score_rule(data, fits, R.Floor())
    # Seen in training (the folds), every non-command row is rejected and every command read.
    assert rep["command_accuracy"] == 1.0 and rep["folds_false_action_rate"] == 0.0
    # Unseen, the near shape is the palm it is closest to; the far one reads as the pointer or the palm.
    assert rep["per_shape"]["near"]["false_action_rate"] == 1.0
    assert rep["per_shape"]["near"]["read_as"] == {"open_palm": 40}
    assert rep["worst_shape"] == "near" and rep["unseen_false_action_rate"] >= 0.5
    assert rep["heldout_photos"] == {"n": 6, "command_accuracy": 1.0, "accuracy": 1.0, "false_action_rate": 0.0}
    line = O.summary_line(rep)
    assert line.startswith("unseen_false_action_rate=") and "worst_shape=near" in line
    assert "command_accuracy=1.0" in line
    # The geometry rule knows an open palm needs three fingers out, not two: the folded palm stays put.
    geo = O.score_rule(data, fits, R.Geometry())
    assert geo["per_shape"]["near"]["false_action_rate"] == 0.0 and geo["command_accuracy"] == 1.0
    table = O.format_table([rep, geo])
    assert table.splitlines()[0].split()[-2:] == ["floor", "geometry"] and "near" in table


def test_fits_are_kept_and_an_interrupted_run_goes_on_where_it_stopped(tmp_path) -> None:
    data = tiny_set(np.random.default_rng(2))
    calls: list[int] = []

    def counted(feat: np.ndarray, shape: np.ndarray, needs_depth: np.ndarray, seed: int) -> O.Model:
        calls.append(seed)
        return Nearest(feat, shape)

    fits = O.run_fits(data, counted, [0, 1], ["near"], store=tmp_path)
    assert len(calls) == 4 and len(list(tmp_path.glob("*.npz"))) == 4
    back = O.load_fits(data, tmp_path, [0, 1], ["near"])
    assert [f.name for f in back.fits] == [f.name for f in fits.fits] == ["fold0", "fold1", "shape:near", "final"]
    assert O.score_rule(data, back, R.Floor()) == O.score_rule(data, fits, R.Floor())
    (tmp_path / "shape--near.npz").unlink()
    again = O.run_fits(data, counted, [0, 1], ["near"], store=tmp_path)
    assert len(calls) == 5 and O.score_rule(data, again, R.Floor()) == O.score_rule(data, fits, R.Floor())
    # A partial set of fits still scores (the shapes it has).
    (tmp_path / "shape--near.npz").unlink()
    assert O.score_rule(data, O.load_fits(data, tmp_path, [0, 1], ["near"]), R.Floor())["per_shape"] == {}


def test_shape_names_of_both_sources_are_one_shape() -> None:
    assert O.shape_key("OK") == O.shape_key("ok") == "ok"
    assert O.shape_key("call_me") == "call" and O.shape_key("horns") == "rock"
    assert O.shape_key("Left") == O.shape_key("Right") == "thumb_sideways"


def test_geometry_rules_on_real_rows() -> None:
    horns = folded(folded(PALM, (9, 10, 11, 12)), (13, 14, 15, 16))  # index and little finger out
    kz = F.normalize_kz42(np.stack([PALM, POINT, horns, horns]))
    labels = np.array(["open_palm", "point_left_user", "point_left_user", "other"])
    assert R.strict_geometry(kz, labels).tolist() == [True, True, False, True]
    out = R.Outputs.of(np.zeros((4, 6)), np.zeros((4, 2)), F.pad_to_input(kz), 1.0)
    assert R.Geometry().accept(None, out, np.array(["fist", "point_left_user", "point_left_user", "other"])).tolist() \
        == [False, True, True, True]


def test_mahalanobis_and_logit_rules_reject_what_lies_far_from_training() -> None:
    rng = np.random.default_rng(3)
    hidden = rng.normal(0, 1, (200, 3))
    shape = np.repeat([0, 1], 100)
    hidden[shape == 1] += 10.0
    logits = np.zeros((200, 6))
    logits[np.arange(200), shape] = 5.0
    feat = F.pad_to_input(np.tile(PALM, (200, 1)))
    train = R.Outputs.of(logits, hidden, feat, 1.0)
    rule = R.parse_rule("maha:0.99")
    state = rule.calibrate(train, shape)
    test = R.Outputs.of(logits[:2], np.array([[0.1, 0.0, 0.0], [30.0, 30.0, 30.0]]), feat[:2], 1.0)
    assert rule.accept(state, test, np.array(["open_palm", "open_palm"])).tolist() == [True, False]
    energy = R.parse_rule("energy:0.95")
    weak = R.Outputs.of(np.full((1, 6), 0.5), hidden[:1], feat[:1], 1.0)
    assert energy.accept(energy.calibrate(train, shape), weak, np.array(["open_palm"])).tolist() == [False]
    both = R.parse_rule("geometry+maha:0.99")
    assert both.name == "geometry+maha:0.99"


@pytest.mark.parametrize("bad", ["maha", "maha:2", "nothing", "energy:x"])
def test_unknown_or_malformed_rules_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        R.parse_rule(bad)


def test_finger_swap_negatives_fit_no_command() -> None:
    rng = np.random.default_rng(4)
    feat = F.pad_to_input(F.normalize_kz42(np.concatenate([PALM + rng.normal(0, 0.01, (50, 42)),
                                                           POINT + rng.normal(0, 0.01, (50, 42))])))
    shape = np.repeat([S.SHAPES.index("palm"), S.SHAPES.index("point")], 50)
    neg, made_from = R.synthetic_negatives(feat, shape, rng, "finger-swap:1.0")
    assert len(neg) > 0 and len(neg) == len(made_from) and neg.shape[1] == F.N_INPUT
    kz = neg[:, : F.N_FEATURES]
    for lab in ("open_palm", "fist", "thumbs_up", "pointing_up", "victory"):
        assert not R.strict_geometry(kz, np.full(len(kz), lab)).any()


def test_nearest_rows_and_upright_rules() -> None:
    rng = np.random.default_rng(5)
    hidden = rng.normal(0, 0.05, (60, 4)) + np.array([1.0, 0.0, 0.0, 0.0])
    shape = np.zeros(60, dtype=np.int64)
    feat = F.pad_to_input(np.tile(PALM, (60, 1)))
    train = R.Outputs.of(np.zeros((60, 6)), hidden, feat, 1.0)
    knn = R.parse_rule("knn:0.99")
    test = R.Outputs.of(np.zeros((2, 6)), np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]), feat[:2], 1.0)
    assert knn.accept(knn.calibrate(train, shape), test, np.array(["open_palm", "open_palm"])).tolist() == [True, False]
    sideways = F.normalize_kz42(np.stack([PALM, PALM]).reshape(2, 21, 2)[:, :, ::-1].reshape(2, 42))  # turned 90°
    rows = F.pad_to_input(np.vstack([PALM, sideways[:1], sideways[1:]]))
    out = R.Outputs.of(np.zeros((3, 6)), np.zeros((3, 1)), rows, 1.0)
    assert R.parse_rule("upright:60").accept(None, out, np.array(["victory", "victory", "open_palm"])).tolist() \
        == [True, False, True]


def test_quick_command_line_on_a_tiny_csv(tmp_path, capsys) -> None:
    """`skyhand eval open-set --quick --no-photos` end to end (the real trainer, 3 epochs) on 6 recorders'
    palms, pointers and two non-command shapes: one table row per shape and the key=value last line."""
    import csv
    import json

    pytest.importorskip("torch")
    from offline import dataset as ds

    rng = np.random.default_rng(6)
    horns = folded(folded(PALM, (9, 10, 11, 12)), (13, 14, 15, 16))
    fist_pinky = folded(folded(folded(PALM, (5, 6, 7, 8)), (9, 10, 11, 12)), (13, 14, 15, 16))
    path = tmp_path / "landmarks" / "landmarks_kz42.csv"
    path.parent.mkdir()
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["source", "group", "label_raw", "target", "mirrored_frame", *ds.KZ42_COLUMNS])
        for g in range(6):
            for base, raw, target in ((PALM, "Open", "open_palm"), (POINT, "Left", "point_left_user"),
                                      (horns, "horns", "other"), (fist_pinky, "Pinky", "other")):
                for x in F.normalize_kz42(base + rng.normal(0, 0.01, (8, 42))):
                    w.writerow(["t", f"g{g}", raw, target, "1", *(f"{v:.4f}" for v in x)])
    out = tmp_path / "report.json"
    argv = ["--data", str(tmp_path), "--quick", "--no-photos", "--fits", str(tmp_path / "fits"),
            "--rules", "floor,geometry-strict", "--json", str(out)]
    assert O.main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1].startswith("unseen_false_action_rate=") and "rule=geometry-strict" in lines[-1]
    assert [ln.split()[0] for ln in lines[1:3]] == ["pinky", "rock"]  # horns is HaGRID's rock
    rep = json.loads(out.read_text())
    assert [r["rule"] for r in rep["reports"]] == ["floor", "geometry-strict"]
    assert set(rep["reports"][0]["per_shape"]) == {"pinky", "rock"}
    # Scored again from the kept fits: the same figures, nothing trained.
    assert O.main([*argv, "--from-fits"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == lines[-1]


def test_thumb_tip_rules_tell_a_four_and_an_ok_from_an_open_palm() -> None:
    p = PALM.reshape(21, 2)
    four = p.copy()
    four[4] = p[5] + 0.5 * (p[17] - p[5]) + np.array([0.0, -0.05])  # thumb tip across the palm
    ok = p.copy()
    ok[4] = ok[8] = p[6]  # thumb and index tips touching
    rows = F.pad_to_input(F.normalize_kz42(np.stack([p.reshape(-1), four.reshape(-1), ok.reshape(-1)])))
    out = R.Outputs.of(np.zeros((3, 6)), np.zeros((3, 1)), rows, 1.0)
    palms = np.array(["open_palm"] * 3)
    assert R.parse_rule("thumb-in:0.2").accept(None, out, palms).tolist() == [True, False, True]
    assert R.parse_rule("circle:0.5").accept(None, out, palms).tolist() == [True, True, False]
    assert R.parse_rule("circle:0.5").accept(None, out, np.array(["fist"] * 3)).tolist() == [True, True, True]


def test_the_pipelines_shape_rule_refuses_a_command_without_its_shape() -> None:
    from services.vision_worker import roi
    from services.vision_worker.detector import Found
    from services.vision_worker.pipeline_config import PIPELINES, pipeline_spec
    from services.vision_worker.reading import Reading, ShapeRule
    from services.vision_worker.shape_rules import CommandShapes

    horns = folded(folded(PALM, (9, 10, 11, 12)), (13, 14, 15, 16))

    def hand(kz: np.ndarray, label: str, handedness: str = "Left", thumb_z: float = -10.0) -> Reading:
        # The camera is not mirrored: x flipped back from the mirrored kz42 convention, scaled to pixels. As a left
        # hand these rows show the palm; the thumb tip 10 px nearer the camera than the rest, as on a palm.
        pts = kz.reshape(21, 2) * np.array([-100.0, 100.0]) + 300.0
        z = np.zeros(21)
        z[4] = thumb_z
        found = Found(np.column_stack([pts, z]), handedness, 1.0)
        return Reading(found, roi.Box(250, 250, 100, 100), label, 0.9)

    hands = [hand(PALM, "open_palm"), hand(POINT, "point_left_user"), hand(horns, "pointing_up"),
             hand(horns, "other"), hand(PALM, "open_palm", "Right", 10.0), hand(PALM, "open_palm", "Right")]
    ShapeRule().apply(hands, None)
    # The back of a right hand with its thumb tip behind the knuckles is refused; with the depth against the
    # handedness (the thumb in front) the palm stands.
    assert [h.label for h in hands] == ["open_palm", "point_left_user", "other", "other", "other", "open_palm"]
    kz = F.normalize_kz42(np.stack([PALM, POINT, horns]))
    assert CommandShapes().fits(kz, ["open_palm", "point_left_user", "pointing_up"]).tolist() == [True, True, False]
    assert CommandShapes(palm_fingers=4).fits(kz[:1], ["open_palm"]).tolist() == [True]
    # On in every pipeline; the spec turns it off.
    assert all(spec.shape_rule for spec in PIPELINES.values())
    assert not pipeline_spec("tracking", shape_rule=False).shape_rule


def test_the_command_line_sends_eval_open_set_to_the_protocol(capsys) -> None:
    from services.cli import main

    assert main(["eval", "open-set", "--rules", "floor,nothing"]) == 2
    assert "unknown rule 'nothing'" in capsys.readouterr().err


def test_front_rule_refuses_a_palm_seen_from_the_back_and_passes_the_unknown() -> None:
    feat = F.pad_to_input(F.normalize_kz42(np.stack([PALM] * 4)))
    out = R.Outputs.of(np.zeros((4, 6)), np.zeros((4, 1)), feat, 1.0, np.array([1, 0, -1, 0], dtype=np.int8))
    pred = np.array(["open_palm", "open_palm", "victory", "fist"])
    assert R.parse_rule("front").accept(None, out, pred).tolist() == [True, False, True, True]
    ext = {"hash": np.array(["a", "b", "c"]), "found": np.array([True, True, False]),
           "points": np.stack([np.column_stack([PALM.reshape(21, 2) * 100, np.zeros(21)])] * 3),
           "handedness": np.array(["Right", "", "Left"])}
    front = O.palm_front(ext)
    assert front[1:].tolist() == [-1, -1] and front[0] in (0, 1)
    ext["handedness"] = np.array(["Left", "", ""])
    assert O.palm_front(ext)[0] == 1 - front[0]  # the other hand: the other side faces the camera


def test_slots_are_cut_from_runs_and_the_commanders_vote_decides_each() -> None:
    from offline import slots as SL

    runs = O.csv_runs(np.array(["g1"] * 5 + ["g2"] * 4), np.array(["a"] * 3 + ["b"] * 2 + ["b"] * 4))
    assert runs.tolist() == [0, 0, 0, 1, 1, 2, 2, 2, 2]
    # Two frames a slot: a run of 3 gives one (its last frame left out), of 2 one, of 4 two.
    assert [s.tolist() for s in SL.slots_of(runs, 2)] == [[0, 1], [3, 4], [5, 6], [7, 8]]
    assert SL.decide_slot(["fist"] * 4 + ["other"] * 6, [0.9] * 10, SL.window()) == "fist"  # near: 40 %
    assert SL.decide_slot(["fist"] * 4 + ["open_palm"] * 6, [0.9] * 10, SL.window()) == "open_palm"
    assert SL.decide_slot(["fist"] * 5 + ["open_palm"] * 5, [0.9] * 10, SL.window()) is None
    assert SL.decide_slot(["other"] * 8 + ["fist"] * 2, [0.9] * 10, SL.window()) is None  # `other`: no command

def test_slot_scores_of_an_unseen_shape_and_of_the_folds() -> None:
    from offline import slots as SL

    data = tiny_set(np.random.default_rng(3))
    data.run = np.repeat(np.arange(len(data.label) // 10 + 1), 10)[: len(data.label)]
    data.run[data.source != "csv"] = -1
    fits = O.run_fits(data, centroid_fit, [0, 1], ["far", "near"])
    rep = SL.score_slots(O.slot_readings(data, fits, R.Floor()), frames=5)
    # Every 10-row block is one recorder's run: two slots of 5; `near` reads as a palm in every frame.
    assert rep["per_shape"]["near"] == {"slots": 8, "acts": 1.0}
    assert rep["command_slot_accuracy"] == 1.0 and rep["folds_slot_false_action_rate"] == 0.0
    geo = SL.score_slots(O.slot_readings(data, fits, R.Geometry()), frames=5)
    assert geo["per_shape"]["near"]["acts"] == 0.0 and geo["command_slot_accuracy"] == 1.0
    table = SL.format_slots([{"rule": "floor", "slots": rep}, {"rule": "geometry", "slots": geo}])
    assert "near" in table and table.splitlines()[1].split()[-2:] == ["floor", "geometry"]


def test_the_shape_rule_knows_a_v_and_an_open_palm_from_their_look_alikes() -> None:
    from services.vision_worker.shape_rules import CommandShapes

    v = folded(folded(PALM, (13, 14, 15, 16)), (17, 18, 19, 20)).reshape(21, 2)
    held = v.copy()  # the thumb folded over the ring and little finger: a V sign
    held[3], held[4] = (v[2] + v[13]) / 2, v[13] * 0.95
    together = held.copy()  # the middle finger along the index: two fingers, no V
    together[10:13] = held[6:9] + (held[9] - held[5]) * 0.3
    reach = PALM.reshape(21, 2).copy()  # the thumb tip reaching past the index tip: an ok with its circle open
    reach[4] = reach[8] + (reach[5] - reach[9]) * 1.6
    reach[3] = (reach[2] + reach[4]) / 2
    rows = F.normalize_kz42(np.stack([x.reshape(-1) for x in (v, held, together, reach, PALM.reshape(21, 2))]))
    labels = ["victory", "victory", "victory", "open_palm", "open_palm"]
    # The thumb held out (a three), the fingers together and the open circle are refused; each check turns off.
    assert CommandShapes().fits(rows, labels).tolist() == [False, True, False, False, True]
    loose = CommandShapes(victory_thumb_across_min=None, victory_min_spread=0.0, palm_tip_pip_min=0.0)
    assert loose.fits(rows, labels).all()


def test_a_pointing_hand_turned_edge_on_in_depth_is_refused_and_a_row_without_depth_passes() -> None:
    from services.vision_worker.shape_rules import CommandShapes, palm_facing

    def turned(kz: np.ndarray, deg: float) -> np.ndarray:
        """The flat hand of the row turned `deg` about the image's vertical axis: x shrinks, z grows."""
        p = kz.reshape(21, 2)
        a = np.radians(deg)
        pts = np.column_stack([p[:, 0] * np.cos(a) * 100.0, p[:, 1] * 100.0, p[:, 0] * np.sin(a) * 100.0])
        return F.hand_features(pts, mirrored=True)

    rows = np.stack([turned(POINT, 15.0), turned(POINT, 70.0), F.pad_to_input(F.normalize_kz42(POINT[None]))[0]])
    facing = palm_facing(rows)
    assert facing[0] == pytest.approx(np.cos(np.radians(15.0)), abs=1e-3)
    assert facing[1] == pytest.approx(np.cos(np.radians(70.0)), abs=1e-3) and np.isnan(facing[2])
    labels = ["point_left_user"] * 3
    assert CommandShapes(palm_min_aspect=0.0).fits(rows, labels).tolist() == [True, False, True]
    assert CommandShapes(palm_min_aspect=0.0, facing_min=None).fits(rows, labels).all()
    # A thumb is held sideways: the check is not asked of it, only of pointing, V and fist.
    assert CommandShapes(palm_min_aspect=0.0).fits(rows[1:2], ["thumbs_up"]).tolist() == \
        CommandShapes(palm_min_aspect=0.0, facing_min=None).fits(rows[1:2], ["thumbs_up"]).tolist()
    out = R.Outputs.of(np.zeros((3, 6)), np.zeros((3, 1)), rows, 1.0, np.full(3, -1, dtype=np.int8))
    assert R.parse_rule("facing:0.8").accept(None, out, np.array(labels)).tolist() == [True, False, True]
    assert R.parse_rule("facing:0.8").accept(None, out, np.array(["open_palm"] * 3)).all()
