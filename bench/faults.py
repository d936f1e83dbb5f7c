"""The fault-injection suite (tests/test_faults.py, and the link cut of tests/test_multi_host.py, which needs root
for its network namespaces) as a benchmark: runs it, prints its table (fault, time to detect,
action, result) and, as its last line, key=value pairs: the tests' counts, the suite's wall time and each timed
fault's time to detect in milliseconds.

    .venv/bin/python bench/faults.py [-k EXPRESSION]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.fault_rig import Row, table  # noqa: E402

SUITE_TIMEOUT_S = 900.0


def counts(summary: str) -> dict[str, int]:
    """pytest's last line ("11 passed, 1 xfailed in 121.59s") as counts."""
    found = {word: int(n) for n, word in re.findall(r"(\d+) (passed|failed|xfailed|xpassed|skipped|errors?)",
                                                    summary)}
    return {k: found.get(k, 0) for k in ("passed", "failed", "xfailed", "xpassed", "skipped")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-k", dest="keyword", help="only the faults whose test names match (pytest -k)")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows_path = Path(tmp) / "rows.json"
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "faults", "tests/test_faults.py",
               "tests/test_multi_host.py"]
        if args.keyword:
            cmd += ["-k", args.keyword]
        env = {**os.environ, "SKYHAND_FAULTS_JSON": str(rows_path),
               "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        started = time.monotonic()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=SUITE_TIMEOUT_S)
        wall_s = time.monotonic() - started
        rows = [Row(**r) for r in json.loads(rows_path.read_text())] if rows_path.is_file() else []
    lines = proc.stdout.strip().splitlines()
    if proc.returncode not in (0, 1):
        print(proc.stdout[-4000:] + proc.stderr[-2000:], file=sys.stderr)
    elif proc.returncode == 1:  # failures: show them before the table
        print("\n".join(lines[:-1])[-6000:])
    print(table(rows))
    tally = counts(lines[-1] if lines else "")
    timed = " ".join(f"{r.key}_ms={r.detect_s * 1000:.0f}" for r in rows if r.key and r.detect_s is not None)
    print(f"faults={len(rows)} " + " ".join(f"{k}={v}" for k, v in tally.items()) + f" suite_s={wall_s:.1f} {timed}")
    return 0 if proc.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
