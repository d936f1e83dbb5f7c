"""Flies every demo scenario on several seeds and counts false actions after the commander's voting.

    .venv/bin/python bench/scenarios.py [--scenarios short-hop,square,stay-put] [--seeds 0,1]
        [--pipeline NAME] [--recover-after S]

Each flight is a full `skyhand demo` (router and four services as processes). Prints one row per flight and,
last, `flights= completed= commands_match= false_actions= approach_moves= ...` so runs compare.
`--scenarios out-of-reach --recover-after 0` against the same without `--recover-after` measures the commander's
range recovery (docs/numbers.md, "Out of reach").
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def fly(scenario: str, seed: int, imagery: str, out: Path, demo_args: list[str]) -> dict:
    report = out / "report.json"
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--scenario", scenario, "--seed", str(seed),
                           "--imagery", imagery, "--out", str(out), "--json", str(report), "--log-level", "WARNING",
                           *demo_args],
                          cwd=ROOT, capture_output=True, text=True, timeout=400)
    if not report.is_file():
        return {"scenario": scenario, "seed": seed, "completed": False, "commands_match": False,
                "false_actions": [], "wall_s": 0.0,
                "failure": f"no report (exit {proc.returncode}): {(proc.stdout + proc.stderr).strip()[-300:]}"}
    data = json.loads(report.read_text())
    for key, default in (("completed", False), ("commands_match", False), ("false_actions", [])):
        data.setdefault(key, default)
    data["seed"] = seed
    data["wall_s"] = time.monotonic() - started
    return data


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", default="short-hop,square,stay-put")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--imagery", default="auto", choices=["auto", "photos", "landmark-templates"])
    ap.add_argument("--pipeline", help="the vision workers' pipeline (default: theirs, tracking)")
    ap.add_argument("--recover-after", type=float, metavar="S",
                    help="the commander's range recovery after S s (0: off; default: its own)")
    args = ap.parse_args()
    demo_args = [*(["--pipeline", args.pipeline] if args.pipeline else []),
                 *(["--recover-after", f"{args.recover_after:g}"] if args.recover_after is not None else [])]
    rows = []
    with tempfile.TemporaryDirectory(prefix="skyhand-scenarios-") as tmp:
        for scenario in args.scenarios.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                print(f"flying {scenario} (seed {seed}) …", file=sys.stderr, flush=True)
                rows.append(fly(scenario, seed, args.imagery, Path(tmp) / f"{scenario}-{seed}", demo_args))
    print(f"{'scenario':<14}{'seed':>5}{'done':>6}{'match':>7}{'false':>7}{'approach':>10}{'flight s':>10}"
          f"{'dev max cm':>12}  failure / false actions")
    for r in rows:
        dev = r.get("path_deviation_cm", {}).get("max", float("nan"))
        note = json.dumps(r["false_actions"]) if r["false_actions"] else (r.get("failure") or "")
        print(f"{r['scenario']:<14}{r['seed']:>5}{int(bool(r['completed'])):>6}{int(bool(r['commands_match'])):>7}"
              f"{len(r['false_actions']):>7}{r.get('approach_moves', 0):>10}{r.get('flight_time_s', 0.0):>10.1f}"
              f"{dev:>12}  {note}")
    completed = sum(bool(r["completed"]) for r in rows)
    matched = sum(bool(r["commands_match"]) for r in rows)
    false = sum(len(r["false_actions"]) for r in rows)
    approach = sum(r.get("approach_moves", 0) for r in rows)
    flight_s = sum(r.get("flight_time_s", 0.0) for r in rows if r["completed"]) / max(1, completed)
    print(f"flights={len(rows)} completed={completed} commands_match={matched} false_actions={false} "
          f"approach_moves={approach} completed_flight_mean_s={flight_s:.1f} "
          f"imagery={rows[0].get('imagery', 'unknown') if rows else 'none'}")
    return 0 if completed == len(rows) and false == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
