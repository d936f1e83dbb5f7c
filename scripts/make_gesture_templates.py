"""Build models/gesture_templates.json: one 21-landmark template per gesture for the simulator.

The simulator's camera falls back on these when no hand photos are present: it places the template of the
gesture the simulated operator shows, adds noise and hands the points to the vision worker as
``CameraImage.landmarks_px``.

Each template is the per-``target`` median of the 42 normalised values of
``$SKYHAND_DATA/landmarks/landmarks_kz42.csv`` (wrist-relative, divided by the largest absolute value),
rescaled so its largest absolute value is 1 again: a median of normalised rows is not itself normalised.

Left and right hands are about half and half in most classes, and a coordinate-wise median of two mirror
images is a hand of neither kind (an open palm came out with its thumb tucked in at x = -0.06 while the
rows' thumbs sit at |x| = 0.46). So, before the median, rows of a class whose meaning survives a left-right
mirror (all but the sideways pointing ones) are mirrored to the class's majority chirality: the sign of the
cross product of the index and pinky knuckles (landmarks 5, 17) about the wrist. ``point_left_user`` and
``point_right_user`` are kept as recorded: mirroring them would swap their meaning.

Values stay in the CSV's MIRRORED (selfie) convention: image-left is the user's own left; the camera negates x
to place them in its unmirrored image.

    .venv/bin/python scripts/make_gesture_templates.py [--data DIR] [--out models/gesture_templates.json]
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

CLASSES = (
    "open_palm", "fist", "thumbs_up", "thumbs_down", "pointing_up", "victory",
    "point_left_user", "point_right_user", "other",
)
FORMAT = "kz42-template-v1"
# Mirroring a sideways pointing hand turns it into the other command, so these keep their rows as recorded.
DIRECTIONAL = frozenset({"point_left_user", "point_right_user"})


def align_chirality(rows: np.ndarray) -> np.ndarray:
    """(n, 21, 2) rows, minority-chirality rows mirrored in x so that all share the majority's."""
    cross = rows[:, 5, 0] * rows[:, 17, 1] - rows[:, 5, 1] * rows[:, 17, 0]
    majority = 1.0 if (cross >= 0).mean() >= 0.5 else -1.0
    out = rows.copy()
    out[np.sign(cross) == -majority, :, 0] *= -1.0
    return out


def build_templates(csv_path: Path) -> dict[str, list[list[float]]]:
    rows: dict[str, list[list[float]]] = defaultdict(list)
    with csv_path.open(newline="") as f:
        reader = csv.DictReader(f)
        columns = [f"{axis}{i}" for i in range(21) for axis in ("x", "y")]
        for row in reader:
            if row["target"] in CLASSES:
                rows[row["target"]].append([float(row[c]) for c in columns])
    missing = [c for c in CLASSES if not rows[c]]
    if missing:
        raise SystemExit(f"error: {csv_path} has no rows for {', '.join(missing)}")
    templates: dict[str, list[list[float]]] = {}
    for name in CLASSES:
        points = np.asarray(rows[name]).reshape(-1, 21, 2)
        if name not in DIRECTIONAL:
            points = align_chirality(points)
        median = np.median(points, axis=0)
        median /= np.abs(median).max()
        templates[name] = [[round(float(x), 4), round(float(y), 4)] for x, y in median]
    return templates


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path(os.environ.get("SKYHAND_DATA", "../shared/data")),
                        help="shared data folder (default: $SKYHAND_DATA or ../shared/data)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "models"
                        / "gesture_templates.json")
    args = parser.parse_args(argv)
    csv_path = args.data / "landmarks" / "landmarks_kz42.csv"
    if not csv_path.is_file():
        print(f"error: {csv_path} not found (set SKYHAND_DATA)", file=sys.stderr)
        return 1
    source = "landmarks/landmarks_kz42.csv: per-target median (chirality-aligned), renormalised"
    classes = build_templates(csv_path)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    # One class per line keeps the committed file small and its diffs readable.
    lines = ",\n".join(f'    {json.dumps(k)}: {json.dumps(v, separators=(",", ":"))}'
                       for k, v in classes.items())
    args.out.write_text(f'{{\n  "format": {json.dumps(FORMAT)},\n  "source": {json.dumps(source)},\n'
                        f'  "classes": {{\n{lines}\n  }}\n}}\n')
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes, {len(classes)} classes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
