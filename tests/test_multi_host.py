"""Each service on its own host: two network namespaces joined by a veth pair stand for an edge machine and the
drone's companion computer, and the simulated drone flies a scenario across them.

The edge host runs the router, the safety monitor, the commander and a vision worker; the drone host runs only
the drone agent, which reaches the router at the edge's address (not loopback). Needs root and `ip` (iproute2);
the namespaces and their addresses are the test's own and are deleted at the end. Every wait is bounded.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
IP = shutil.which("ip")
pytestmark = [pytest.mark.e2e, pytest.mark.skipif(
    IP is None or not hasattr(os, "geteuid") or os.geteuid() != 0,
    reason="network namespaces need root and iproute2")]

# Waits for the drone's telemetry on the edge host, prints one JSON line with how the scenario ended.
WATCH = """
import json, sys, threading, time
from shared.bus import Bus
from shared.config import BusSettings
from shared.keys import Service, Topic
from shared.messages import Telemetry
endpoint, deadline_s = sys.argv[1], float(sys.argv[2])
seen = {}
done = threading.Event()
def on_telemetry(t):
    seen.update(sender=t.sender, step=t.scenario_step, done=t.scenario_done, failed=t.scenario_failed,
                state=t.flight_state.value, count=seen.get("count", 0) + 1)
    if t.scenario_done or t.scenario_failed:
        done.set()
bus = Bus(BusSettings(connect=[endpoint]), "sky1", Service.RECORDER, "watch")
bus.subscribe(Topic.TELEMETRY, Telemetry, on_telemetry)
done.wait(deadline_s)
bus.close()
print(json.dumps(seen), flush=True)
"""


def ip(*args: str) -> None:
    subprocess.run([IP, *args], check=True, capture_output=True, timeout=10)


@pytest.fixture()
def two_hosts():
    tag = os.getpid() % 100000
    edge, drone = f"skyhand-edge-{tag}", f"skyhand-drone-{tag}"
    subnet = f"10.213.{tag % 250}"
    try:
        ip("netns", "add", edge)
        ip("netns", "add", drone)
    except subprocess.CalledProcessError as exc:
        for ns in (edge, drone):
            subprocess.run([IP, "netns", "del", ns], capture_output=True, timeout=10)
        pytest.skip(f"cannot create network namespaces here: {exc.stderr.decode().strip()}")
    try:
        ip("link", "add", f"skv{tag}e", "type", "veth", "peer", "name", f"skv{tag}d")
        ip("link", "set", f"skv{tag}e", "netns", edge)
        ip("link", "set", f"skv{tag}d", "netns", drone)
        for ns, dev, addr in ((edge, f"skv{tag}e", f"{subnet}.1"), (drone, f"skv{tag}d", f"{subnet}.2")):
            ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            ip("-n", ns, "link", "set", dev, "up")
            ip("-n", ns, "link", "set", "lo", "up")
        yield edge, drone, f"{subnet}.1"
    finally:
        for ns in (edge, drone):
            subprocess.run([IP, "netns", "del", ns], capture_output=True, timeout=10)


def test_a_scenario_flies_with_the_drone_agent_on_another_host(two_hosts, tmp_path):
    edge, drone, edge_addr = two_hosts
    endpoint = f"tcp/{edge_addr}:7447"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    children: list[subprocess.Popen] = []

    def start(ns: str, name: str, *args: str) -> subprocess.Popen:
        log = (tmp_path / f"{name}.log").open("w")
        child = subprocess.Popen([IP, "netns", "exec", ns, sys.executable, *args], cwd=ROOT, env=env,
                                 stdout=log, stderr=subprocess.STDOUT)
        children.append(child)
        return child

    def logs() -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(tmp_path.glob("*.log")))

    common = ["--connect", endpoint, "--log-level", "WARNING"]
    try:
        start(edge, "router", "-m", "services.cli", "router", "--listen", endpoint)
        start(edge, "safety-monitor", "-m", "services.cli", "run", "safety-monitor", *common)
        start(edge, "commander", "-m", "services.cli", "run", "commander", *common)
        start(edge, "vision-worker", "-m", "services.cli", "run", "vision-worker", *common, "--instance", "edge-1")
        start(drone, "drone-agent", "-m", "services.cli", "run", "drone-agent", *common, "--instance", "companion",
              "--scenario", "short-hop", "--imagery", "landmark-templates")
        watch = subprocess.run([IP, "netns", "exec", edge, sys.executable, "-c", WATCH, endpoint, "90"], cwd=ROOT,
                               env=env, capture_output=True, text=True, timeout=140)
        lines = watch.stdout.strip().splitlines()
        assert watch.returncode == 0 and lines, watch.stderr[-2000:] + logs()
        seen = json.loads(lines[-1])
        assert seen.get("sender") == "companion", logs()  # telemetry crossed from the drone's host
        assert seen.get("done") and not seen.get("failed"), f"{seen}\n{logs()}"
        assert seen.get("state") == "landed", f"{seen}\n{logs()}"
    finally:
        for child in reversed(children):
            child.terminate()
        for child in children:
            try:
                child.wait(10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait(5)
