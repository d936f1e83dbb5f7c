"""Frames and acknowledgements over a rate-limited drone→edge link: what the QoS profiles buy when Wi-Fi is slow.

Two network namespaces joined by a veth pair stand for the drone's companion computer and the edge machine; the
drone's side of the link is limited with `tc … tbf` (the kernel here has no netem, so no delay or loss is added).
On the drone host a sender publishes 720p JPEG frames at the camera's rate (FRAME profile: best effort, dropped
under congestion) and command acknowledgements at 10 Hz (COMMAND profile: reliable, real-time priority), as the
drone agent does; on the edge host a receiver, beside the router, times each arrival. Both hosts share one clock.

With --onboard the drone host recognises the frames itself (a vision worker on the companion, docs/running.md):
what crosses the link is then one gesture message per frame (GESTURE on the STATE profile, with a hand's 21
landmarks, as the worker publishes it) instead of the frame, beside the same acks.

Prints a table of delivery and one-way latency per link rate and, as its last line, key=value pairs.
Needs root and iproute2 (ip, tc); everything it creates is deleted at the end.
    sudo .venv/bin/python bench/link.py [--rates 0,20,8,4] [--seconds 8] [--fps 15] [--onboard]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

if TYPE_CHECKING:
    from shared.messages import Gesture

ACK_HZ = 10.0
CONNECT_S = 30.0  # how long the sender and the receiver wait for the router before giving up


def scene_image() -> np.ndarray:
    """A real photo (a shared scene) at 1280×720: flat test images compress far better than a camera's frames."""
    import cv2

    from shared.config import data_dir

    root = data_dir()
    images = sorted((root / "scenes" / "images").glob("*.jpg")) if root is not None else []
    if not images:
        raise SystemExit("error: no scenes in the shared data (set SKYHAND_DATA)")
    scene = cv2.imread(str(images[0]))
    if scene is None:
        raise SystemExit(f"error: cannot read {images[0]}")
    return cv2.resize(scene, (1280, 720), interpolation=cv2.INTER_LINEAR)


def scene_jpeg(quality: int) -> bytes:
    """:func:`scene_image` as the camera loop would send it."""
    import cv2

    img = scene_image()
    ok, jpeg = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    assert ok
    return jpeg.tobytes()


def gesture_message(seq: int) -> Gesture:
    """What an onboard vision worker publishes for a frame with one hand in it."""
    from shared.messages import Gesture, Hand, now_ns

    landmarks = [(0.5 + 0.01 * i, 0.4 + 0.005 * i, -0.002 * i) for i in range(21)]
    hand = Hand(gesture="victory", score=0.97, handedness="Right", box_px=(600.0, 300.0, 40.0, 60.0),
                landmarks=landmarks)
    stamp = now_ns()
    return Gesture(stamp_ns=stamp, frame_seq=seq, gesture="victory",
                   score=0.97, hands=[hand], frame_publish_ns=stamp, received_ns=stamp, publish_ns=stamp,
                   timings_ms={"decode": 2.1, "landmarks": 20.3, "classify": 0.6}, worker="onboard",
                   model_hash="c018b6fc5a2d", operator_distance_m=3.2, operator_distance_max_m=3.2)


def run_sender(endpoint: str, seconds: float, fps: float, quality: int, onboard: bool) -> int:
    from shared.bus import Bus, QoS
    from shared.codec import encode
    from shared.config import BusSettings
    from shared.keys import Service, Topic
    from shared.messages import ActionResult, CommandAck, Frame, now_ns

    jpeg = b"" if onboard else scene_jpeg(quality)
    # No shared memory: the two namespaces share this machine's memory, and frames must cross the link.
    bus = Bus(BusSettings(connect=[endpoint], shared_memory=False), "bench", Service.DRONE_AGENT, "link-sender",
              give_up_after_s=CONNECT_S)
    frames = bus.publisher(Topic.GESTURE, QoS.STATE) if onboard else bus.publisher(Topic.CAMERA, QoS.FRAME)
    acks = bus.publisher(Topic.COMMAND_ACK, QoS.COMMAND)
    message_bytes = len(encode(gesture_message(0))) if onboard else len(jpeg)
    time.sleep(1.0)  # the receiver's subscriptions reach this session
    start = time.monotonic()
    sent_frames = sent_acks = 0
    next_frame = next_ack = start
    while time.monotonic() - start < seconds:
        now = time.monotonic()
        if now >= next_frame:
            frames.put(gesture_message(sent_frames) if onboard else
                       Frame(stamp_ns=now_ns(), width=1280, height=720, jpeg=jpeg, publish_ns=now_ns()))
            sent_frames += 1
            next_frame += 1.0 / fps
        if now >= next_ack:
            acks.put(CommandAck(stamp_ns=now_ns(), command_seq=sent_acks, command_sender="bench", name="hover",
                                result=ActionResult.ACCEPTED, command_publish_ns=now_ns(), received_ns=now_ns()))
            sent_acks += 1
            next_ack += 1.0 / ACK_HZ
        time.sleep(max(0.0, min(next_frame, next_ack) - time.monotonic()))
    time.sleep(2.0)  # let the queues drain before the session goes
    bus.close()
    print(json.dumps({"frames": sent_frames, "acks": sent_acks, "frame_bytes": message_bytes}), flush=True)
    return 0


def run_receiver(endpoint: str, seconds: float, onboard: bool) -> int:
    from shared.bus import Bus
    from shared.config import BusSettings
    from shared.keys import Service, Topic
    from shared.messages import CommandAck, Frame, Gesture, now_ns

    frame_ms: list[float] = []
    ack_ms: list[float] = []
    lock = threading.Lock()

    def on_frame(f: Frame | Gesture) -> None:
        with lock:
            frame_ms.append((now_ns() - f.publish_ns) / 1e6)

    def on_ack(a: CommandAck) -> None:
        with lock:
            ack_ms.append((now_ns() - a.stamp_ns) / 1e6)

    bus = Bus(BusSettings(connect=[endpoint], shared_memory=False), "bench", Service.VISION_WORKER, "link-receiver",
              give_up_after_s=CONNECT_S)
    if onboard:
        bus.subscribe(Topic.GESTURE, Gesture, on_frame)
    else:
        bus.subscribe(Topic.CAMERA, Frame, on_frame)
    bus.subscribe(Topic.COMMAND_ACK, CommandAck, on_ack)
    print("ready", flush=True)
    time.sleep(seconds)
    bus.close()
    with lock:
        print(json.dumps({"frame_ms": frame_ms, "ack_ms": ack_ms}), flush=True)
    return 0


class Link:
    """Two namespaces and a veth pair; the drone's end limited by tbf (or not, at rate 0)."""

    def __init__(self) -> None:
        tag = os.getpid() % 100000
        self.drone, self.edge = f"skyhand-bench-drone-{tag}", f"skyhand-bench-edge-{tag}"
        self.drone_dev, self.edge_dev = f"skb{tag}d", f"skb{tag}e"
        self.edge_addr = f"10.214.{tag % 250}.1"
        self.drone_addr = f"10.214.{tag % 250}.2"

    def __enter__(self) -> Link:
        try:
            self._ip("netns", "add", self.drone)
            self._ip("netns", "add", self.edge)
            self._ip("link", "add", self.drone_dev, "type", "veth", "peer", "name", self.edge_dev)
            for ns, dev, addr in ((self.drone, self.drone_dev, self.drone_addr),
                                  (self.edge, self.edge_dev, self.edge_addr)):
                self._ip("link", "set", dev, "netns", ns)
                self._ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
                self._ip("-n", ns, "link", "set", dev, "up")
                self._ip("-n", ns, "link", "set", "lo", "up")
        except RuntimeError as exc:
            self.__exit__()
            raise RuntimeError(f"cannot build the two namespaces here: {exc}") from exc
        return self

    def __exit__(self, *_: object) -> None:
        for ns in (self.drone, self.edge):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)

    def limit(self, mbit: float) -> None:
        subprocess.run(["ip", "netns", "exec", self.drone, "tc", "qdisc", "del", "dev", self.drone_dev, "root"],
                       capture_output=True, timeout=10)
        if mbit > 0:
            # A burst of 10 ms at the rate (at least 16 kB) and a queue of 100 ms: a Wi-Fi link's buffer, roughly.
            burst = max(16_000, int(mbit * 1e6 / 8 * 0.01))
            self._run("ip", "netns", "exec", self.drone, "tc", "qdisc", "add", "dev", self.drone_dev, "root", "tbf",
                      "rate", f"{mbit}mbit", "burst", str(burst), "latency", "100ms")

    def python(self, ns: str, *args: str) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *args], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def _ip(self, *args: str) -> None:
        self._run("ip", *args)

    @staticmethod
    def _run(*cmd: str) -> None:
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)}: {done.stderr.strip()}")


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="0,20,8,4", help="drone→edge link rates in Mbit/s, 0 = not limited")
    ap.add_argument("--seconds", type=float, default=8.0, help="seconds of traffic per rate")
    ap.add_argument("--fps", type=float, default=15.0)
    ap.add_argument("--quality", type=int, default=80, help="JPEG quality of the frames (the drone agent's default)")
    ap.add_argument("--sndbuf", type=int, default=0, metavar="BYTES",
                    help="the drone's TCP send buffer (Zenoh's so_sndbuf on its endpoint); 0 = the system's")
    ap.add_argument("--onboard", action="store_true",
                    help="recognition on the drone: one gesture message per frame crosses the link, not the frame")
    ap.add_argument("--role", choices=("send", "receive"), help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role == "send":
        return run_sender(args.endpoint, args.seconds, args.fps, args.quality, args.onboard)
    if args.role == "receive":
        return run_receiver(args.endpoint, args.seconds + 5.0, args.onboard)

    if shutil.which("ip") is None or shutil.which("tc") is None or os.geteuid() != 0:
        print("error: bench/link.py needs root and iproute2 (ip, tc) to build its two network namespaces",
              file=sys.stderr)
        return 2
    rates = [float(r) for r in args.rates.split(",")]
    try:
        rows = measure(args, rates)
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    report(rows, args.fps, args.onboard)
    return 0


def measure(args: argparse.Namespace, rates: list[float]) -> list[dict]:
    rows = []
    with Link() as link:
        endpoint = f"tcp/{link.edge_addr}:7447"
        router = link.python(link.edge, "-m", "services.cli", "router", "--listen", endpoint, "--log-level", "WARNING")
        try:
            time.sleep(1.5)
            for mbit in rates:
                link.limit(mbit)
                label = "not limited" if mbit <= 0 else f"{mbit:g} Mbit/s"
                what = "gestures (recognition onboard)" if args.onboard else "frames"
                print(f"link {label}: {args.seconds:g} s of {what} at {args.fps:g} fps and acks at {ACK_HZ:g} Hz …",
                      file=sys.stderr, flush=True)
                mode = ["--onboard"] if args.onboard else []
                receiver = link.python(link.edge, __file__, "--role", "receive", "--endpoint", endpoint,
                                       "--seconds", str(args.seconds), *mode)
                assert receiver.stdout is not None
                if receiver.stdout.readline().strip() != "ready":
                    raise RuntimeError(f"receiver did not start: {receiver.stderr.read() if receiver.stderr else ''}")
                drone_endpoint = endpoint + (f"#so_sndbuf={args.sndbuf}" if args.sndbuf else "")
                sender = link.python(link.drone, __file__, "--role", "send", "--endpoint", drone_endpoint,
                                     "--seconds", str(args.seconds), "--fps", str(args.fps),
                                     "--quality", str(args.quality), *mode)
                sent_out, sent_err = sender.communicate(timeout=args.seconds + 60)
                got_out, got_err = receiver.communicate(timeout=args.seconds + 60)
                if sender.returncode or receiver.returncode:
                    raise RuntimeError(f"sender/receiver failed:\n{sent_err[-1500:]}\n{got_err[-1500:]}")
                sent, got = json.loads(sent_out.strip().splitlines()[-1]), json.loads(got_out.strip().splitlines()[-1])
                rows.append({"mbit": mbit, "label": label, "frame_kb": sent["frame_bytes"] / 1000,
                             "offered_mbit": sent["frame_bytes"] * 8 * args.fps / 1e6,
                             "sent_fps": sent["frames"] / args.seconds,
                             "frames": len(got["frame_ms"]) / max(1, sent["frames"]),
                             "acks": len(got["ack_ms"]) / max(1, sent["acks"]),
                             "frame_p50": pct(got["frame_ms"], 50), "frame_p99": pct(got["frame_ms"], 99),
                             "ack_p50": pct(got["ack_ms"], 50), "ack_p99": pct(got["ack_ms"], 99)})
        finally:
            router.terminate()
            router.wait(10)
    return rows


def report(rows: list[dict], fps: float, onboard: bool = False) -> None:
    first = rows[0]
    # Onboard, the per-frame message is a gesture: the columns and keys say so.
    what, noun = ("gesture", "gestures") if onboard else ("frame", "frames")
    size = f"{first['frame_kb'] * 1000:.0f} B" if onboard else f"{first['frame_kb']:.0f} kB"
    print(f"drone→edge link, {noun} of {size} at {fps:g} Hz "
          f"({first['offered_mbit']:.2f} Mbit/s offered), acks at {ACK_HZ:g} Hz; one-way latency in ms")
    print(f"{'link':<14}{'sent/s':>9}{noun + ' in':>12}{what + ' p50':>13}{what + ' p99':>13}{'acks in':>9}"
          f"{'ack p50':>9}{'ack p99':>9}")
    for r in rows:
        print(f"{r['label']:<14}{r['sent_fps']:>9.1f}{r['frames']:>12.1%}{r['frame_p50']:>13.1f}{r['frame_p99']:>13.1f}"
              f"{r['acks']:>9.1%}{r['ack_p50']:>9.1f}{r['ack_p99']:>9.1f}")
    pairs = []
    for r in rows:
        key = "unlimited" if r["mbit"] <= 0 else f"{r['mbit']:g}mbit"
        pairs += [f"fps_sent_{key}={r['sent_fps']:.1f}", f"{noun}_delivered_{key}={r['frames']:.3f}",
                  f"{what}_p99_ms_{key}={r['frame_p99']:.1f}",
                  f"acks_delivered_{key}={r['acks']:.3f}", f"ack_p99_ms_{key}={r['ack_p99']:.1f}"]
    size_key = f"gesture_bytes={first['frame_kb'] * 1000:.0f}" if onboard else f"frame_kb={first['frame_kb']:.0f}"
    print(" ".join([size_key, *pairs]))


if __name__ == "__main__":
    sys.exit(main())
