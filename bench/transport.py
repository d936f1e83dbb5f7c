"""Transport overhead of one 1280×720 JPEG frame: Skyhand envelope and Zenoh through a loopback router.

Prints a table of p50/p99 and, as its last line, key=value pairs.
    .venv/bin/python bench/transport.py [--frames 400] [--rate-hz 60]
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from services.launcher import free_port
from shared.bus import Bus, QoS, run_router
from shared.codec import decode, encode
from shared.config import BusSettings
from shared.keys import Service, Topic
from shared.messages import Frame, now_ns


def test_jpeg(quality: int = 80) -> bytes:
    rng = np.random.default_rng(0)
    img = np.zeros((720, 1280, 3), np.uint8)
    img[:] = np.linspace(60, 200, 1280, dtype=np.uint8)[None, :, None]
    noisy = cv2.add(img, rng.integers(0, 40, img.shape, dtype=np.uint8))
    cv2.circle(noisy, (640, 360), 120, (40, 120, 220), -1)
    ok, jpeg = cv2.imencode(".jpg", noisy, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    assert ok
    return jpeg.tobytes()


def pct(values: list[float]) -> tuple[float, float]:
    arr = np.asarray(values)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--rate-hz", type=float, default=60.0)
    args = ap.parse_args()

    jpeg = test_jpeg()
    frame = Frame(drone="bench", seq=0, stamp_ns=now_ns(), width=1280, height=720, jpeg=jpeg, publish_ns=now_ns())
    codec_ms = []
    for i in range(2000):
        t0 = time.perf_counter_ns()
        decode(encode(frame.model_copy(update={"seq": i})), Frame)
        codec_ms.append((time.perf_counter_ns() - t0) / 1e6)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    stop = threading.Event()
    threading.Thread(target=run_router, args=([endpoint], stop), daemon=True).start()
    time.sleep(0.5)
    settings = BusSettings(connect=[endpoint])
    sender = Bus(settings, "bench", Service.DRONE_AGENT, "sender")
    receiver = Bus(settings, "bench", Service.VISION_WORKER, "receiver")
    one_way_ms: list[float] = []
    done = threading.Event()

    def on_frame(f: Frame) -> None:
        one_way_ms.append((now_ns() - f.publish_ns) / 1e6)
        if len(one_way_ms) >= args.frames:
            done.set()

    receiver.subscribe(Topic.CAMERA, Frame, on_frame)
    pub = sender.publisher(Topic.CAMERA, QoS.FRAME)
    time.sleep(0.5)
    period = 1.0 / args.rate_hz
    deadline = time.monotonic() + args.frames * period * 3 + 10
    seq = 0
    while not done.is_set() and time.monotonic() < deadline:
        pub.put(Frame(stamp_ns=now_ns(), width=1280, height=720, jpeg=jpeg, publish_ns=now_ns()))
        seq += 1
        time.sleep(period)
    sender.close()
    receiver.close()
    stop.set()

    c50, c99 = pct(codec_ms)
    t50, t99 = pct(one_way_ms) if one_way_ms else (float("nan"),) * 2
    loss = 1 - len(one_way_ms) / max(seq, 1)
    print(f"One 1280x720 JPEG frame ({len(jpeg) / 1000:.0f} kB), {len(one_way_ms)} of {seq} frames "
          f"received at {args.rate_hz:.0f} Hz")
    print(f"{'step':<46}{'p50 ms':>10}{'p99 ms':>10}")
    print(f"{'envelope encode+decode (msgpack + pydantic)':<46}{c50:>10.3f}{c99:>10.3f}")
    print(f"{'publish -> subscriber callback (via router)':<46}{t50:>10.3f}{t99:>10.3f}")
    print(f"transport_p50_ms={t50:.3f} transport_p99_ms={t99:.3f} codec_p50_ms={c50:.3f} codec_p99_ms={c99:.3f} "
          f"frame_kb={len(jpeg) / 1000:.0f} frames={len(one_way_ms)} loss_ratio={loss:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
