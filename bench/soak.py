"""A long simulated flight with two vision workers and faults on a schedule: do the services stay flat?

Starts a router, the safety monitor, the commander, two vision workers and the drone agent on this host (as
`skyhand up` does, commands signed with a key of the run's own), flying a scenario made for the run: take off, then
forward, left, back, right and a hover, over and over, then land (landmark templates by default, so recognition is
not what is measured; a battery that lasts the run). Every --fault-every seconds one fault, in turn: a vision
worker killed and restarted 5 s later, a vision worker stopped (SIGSTOP) for 3 s, the commander killed and
restarted 3 s later. Every --sample-every seconds it reads each service's resident memory, open files and threads
from /proc; every --report-every minutes it prints a table, and at the end each service's growth from its first
sample after the warm-up (a restarted service from its restart) and, as its last line, key=value pairs.

    .venv/bin/python bench/soak.py [--minutes 30] [--report-every 5] [--fault-every 120] [--imagery photos]
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from services.launcher import Child, Launcher, free_port, wait_for_port  # noqa: E402
from shared import auth  # noqa: E402

LOOP = """  - {gesture: victory, command: forward, distance_m: 0.6}
  - {gesture: point_left_user, command: left, distance_m: 0.6}
  - {gesture: thumbs_up, command: back, distance_m: 0.6}
  - {gesture: point_right_user, command: right, distance_m: 0.6}
  - {gesture: open_palm, command: hover, hold_s: 3.0}
"""
LOOP_S = 25.0  # about how long one loop flies


@dataclass
class Sample:
    rss_mb: float
    fds: int
    threads: int


@dataclass
class Track:
    """One service's samples since its process started (a restart starts a new track)."""

    pid: int
    samples: list[tuple[float, Sample]] = field(default_factory=list)


def read_proc(pid: int) -> Sample | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return Sample(rss_mb=int(fields["VmRSS"].split()[0]) / 1024, fds=fds, threads=int(fields["Threads"]))


def scenario_file(folder: Path, minutes: float) -> Path:
    loops = max(1, round(minutes * 60 / LOOP_S))
    path = folder / "soak.yaml"
    path.write_text("name: soak\ndescription: the soak's flight, made by bench/soak.py\nstart: {distance_m: 2.0}\n"
                    "steps:\n  - {gesture: thumbs_up, command: takeoff}\n" + LOOP * loops
                    + "  - {gesture: fist, command: land}\n")
    return path


class Soak:
    def __init__(self, args: argparse.Namespace, folder: Path) -> None:
        self.args = args
        self.folder = folder
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        key = folder / "keys" / "sky1.key"
        auth.write_key(key, auth.new_key(), overwrite=True)
        self.launcher = Launcher(log_dir=folder / "logs", env={"SKYHAND_KEY_FILE": str(key)})
        self.children: dict[str, Child] = {}
        self.tracks: dict[str, list[Track]] = {}
        self.faults: list[str] = []
        self.lock = threading.Lock()

    def start(self, name: str, args: list[str]) -> None:
        common = ["--connect", self.endpoint, "--log-level", "WARNING"]
        child = self.launcher.start(name, [*args[:2], *common, *args[2:]] if args[0] == "run" else args,
                                    stop_timeout_s=40.0 if name == "drone-agent" else 5.0)
        with self.lock:
            self.children[name] = child
            self.tracks.setdefault(name, []).append(Track(child.process.pid))

    def up(self) -> None:
        self.start("router", ["router", "--listen", self.endpoint, "--log-level", "WARNING"])
        if not wait_for_port("127.0.0.1", self.port, 30.0):
            raise SystemExit(f"error: the router did not open {self.endpoint}")
        self.start("safety-monitor", ["run", "safety-monitor", "--instance", "safety-1"])
        self.start("commander", ["run", "commander", "--instance", "commander-1"])
        for i in (1, 2):
            self.start(f"vision-worker-{i}", ["run", "vision-worker", "--instance", f"worker-{i}"])
        self.start("drone-agent", ["run", "drone-agent", "--instance", "agent-1", "--fps", str(self.args.fps),
                                   "--scenario", str(scenario_file(self.folder, self.args.minutes)),
                                   "--imagery", self.args.imagery, "--set", "sim.battery_drain_pct_per_s=0.01"])

    def restart(self, name: str, args: list[str], after_s: float, how: str) -> None:
        child = self.children[name]
        child.process.kill() if how == "kill" else child.process.terminate()
        child.process.wait(10)
        time.sleep(after_s)
        self.start(name, args)

    def fault(self, n: int) -> str:
        which = n % 3
        if which == 0:
            self.restart("vision-worker-2", ["run", "vision-worker", "--instance", "worker-2"], 5.0, "kill")
            return "vision worker 2 killed, restarted 5 s later"
        if which == 1:
            pid = self.children["vision-worker-1"].process.pid
            os.kill(pid, signal.SIGSTOP)
            time.sleep(3.0)
            os.kill(pid, signal.SIGCONT)
            return "vision worker 1 stopped (SIGSTOP) for 3 s"
        self.restart("commander", ["run", "commander", "--instance", "commander-1"], 3.0, "kill")
        return "commander killed, restarted 3 s later"

    def sample(self, now: float) -> None:
        with self.lock:
            for tracks in self.tracks.values():
                got = read_proc(tracks[-1].pid)
                if got is not None:
                    tracks[-1].samples.append((now, got))

    def dead(self) -> list[str]:
        with self.lock:
            return [n for n, c in self.children.items() if c.process.poll() is not None]


def growth(track: Track, since: float) -> tuple[Sample, Sample] | None:
    kept = [s for t, s in track.samples if t >= since]
    return (kept[0], kept[-1]) if len(kept) >= 2 else None


def report(soak: Soak, started: float, warmup_s: float) -> list[tuple[str, Sample, Sample]]:
    rows = []
    for name, tracks in soak.tracks.items():
        track = tracks[-1]
        first_at = track.samples[0][0] if track.samples else started
        pair = growth(track, max(started + warmup_s, first_at + warmup_s if len(tracks) > 1 else 0.0))
        if pair is not None:
            rows.append((name, *pair))
    print(f"\n{'service':<18}{'RSS MB':>10}{'Δ MB':>8}{'files':>7}{'Δ':>5}{'threads':>9}{'Δ':>5}")
    for name, first, last in rows:
        print(f"{name:<18}{last.rss_mb:>10.1f}{last.rss_mb - first.rss_mb:>+8.1f}{last.fds:>7}"
              f"{last.fds - first.fds:>+5}{last.threads:>9}{last.threads - first.threads:>+5}", flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--report-every", type=float, default=5.0, metavar="MIN")
    ap.add_argument("--sample-every", type=float, default=10.0, metavar="S")
    ap.add_argument("--fault-every", type=float, default=120.0, metavar="S", help="0: no faults")
    ap.add_argument("--warmup", type=float, default=2.0, metavar="MIN",
                    help="growth is measured from this long after the start (models load, caches fill)")
    ap.add_argument("--imagery", default="landmark-templates", choices=["landmark-templates", "photos"])
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--out", type=Path, help="logs folder (default: a temporary one)")
    args = ap.parse_args()
    folder = args.out or Path(tempfile.mkdtemp(prefix="skyhand-soak-"))
    folder.mkdir(parents=True, exist_ok=True)
    soak = Soak(args, folder)
    print(f"soak: {args.minutes:g} min, two workers, a fault every {args.fault_every:g} s; logs in {folder / 'logs'}",
          flush=True)
    started = time.monotonic()
    end = started + args.minutes * 60
    next_sample = next_report = started
    next_fault = started + args.fault_every if args.fault_every > 0 else float("inf")
    lost: list[str] = []
    rows: list[tuple[str, Sample, Sample]] = []
    states: dict[str, int] = {}
    with soak.launcher:
        soak.up()
        from shared.bus import Bus
        from shared.config import BusSettings
        from shared.keys import Service, Topic
        from shared.messages import Telemetry

        watch = Bus(BusSettings(connect=[soak.endpoint]), "sky1", Service.RECORDER, "soak", give_up_after_s=30)
        watch.subscribe(Topic.TELEMETRY, Telemetry,
                        lambda t: states.__setitem__(t.flight_state.value, states.get(t.flight_state.value, 0) + 1))
        try:
            while time.monotonic() < end:
                now = time.monotonic()
                if now >= next_sample:
                    soak.sample(now)
                    next_sample += args.sample_every
                if now >= next_fault:
                    done = soak.fault(len(soak.faults))
                    soak.faults.append(done)
                    print(f"{(now - started) / 60:6.1f} min  fault: {done}", flush=True)
                    next_fault += args.fault_every
                if now >= next_report + args.report_every * 60:
                    next_report += args.report_every * 60
                    print(f"\n--- after {(now - started) / 60:.1f} min", end="")
                    report(soak, started, args.warmup * 60)
                lost = [n for n in soak.dead() if n != "drone-agent"]
                if lost:
                    print(f"error: {', '.join(lost)} exited on its own; see {folder / 'logs'}", file=sys.stderr)
                    break
                time.sleep(0.5)
            soak.sample(time.monotonic())
            print(f"\n--- at the end, {(time.monotonic() - started) / 60:.1f} min", end="")
            rows = report(soak, started, args.warmup * 60)
        except KeyboardInterrupt:
            print("stopped", file=sys.stderr)
        finally:
            watch.close()
    flying = states.get("flying", 0) / max(1, sum(states.values()))
    print(f"\ndrone telemetry: {', '.join(f'{k} {v}' for k, v in sorted(states.items()))} ({flying:.0%} flying)")
    rss = max((last.rss_mb - first.rss_mb for _, first, last in rows), default=0.0)
    fds = max((last.fds - first.fds for _, first, last in rows), default=0)
    threads = max((last.threads - first.threads for _, first, last in rows), default=0)
    print(f"minutes={args.minutes:g} flying_share={flying:.2f} services={len(rows)} faults={len(soak.faults)} "
          f"services_lost={len(lost)} "
          f"rss_growth_max_mb={rss:.1f} open_files_growth_max={fds} threads_growth_max={threads}")
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main())
