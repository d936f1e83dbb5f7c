"""``skyhand emulate tello|mavlink``: a vehicle emulator in the foreground until Ctrl-C.

Each emulator is a module with ``add_arguments(parser)`` (its own ports and options) and
``serve(args, world, stop)`` (binds the ports, speaks the protocol until ``stop``). This module adds what they share:
the simulated world they fly and, with ``--connect``, its ground truth on the bus for a demo or a recorder.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import threading

from services.emulators.world import EmulatedWorld, WorldSettings
from shared.config import BusSettings
from shared.keys import check_id
from shared.service import setup_logging, stop_on_signals

log = logging.getLogger("skyhand.emulator")

# name → (module, what it emulates)
EMULATORS = {
    "tello": ("services.emulators.tello", "a DJI Tello: SDK 2.0 commands, state and H.264 video over UDP"),
    "mavlink": ("services.emulators.mavlink", "an ArduPilot or PX4 autopilot speaking MAVLink, as its SITL does"),
}


def parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="skyhand emulate",
                                  description="Run a vehicle emulator until Ctrl-C: the real vehicle's wire protocol "
                                              "on its usual ports, flying Skyhand's simulator.")
    sub = top.add_subparsers(dest="emulator", required=True)
    for name, (module, summary) in EMULATORS.items():
        p = sub.add_parser(name, help=summary, description=f"Emulate {summary}.")
        p.add_argument("--bind", default="127.0.0.1", metavar="ADDRESS",
                       help="address to bind the vehicle's ports on (default 127.0.0.1; 0.0.0.0 for every one)")
        p.add_argument("--scenario", default="square", help="what the simulated operator does (default square)")
        p.add_argument("--imagery", default="auto", choices=["auto", "photos", "landmark-templates"],
                       help="what the operator's hand looks like in the video (default auto: photos when found)")
        p.add_argument("--seed", type=int, default=0, help="the simulator's seed (photos, wind)")
        p.add_argument("--fps", type=float, default=30.0, help="camera frame rate (default 30)")
        p.add_argument("--battery", type=float, default=100.0, metavar="PCT", help="battery at start (default 100)")
        p.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help="also publish the scenario's ground truth (sim/scenario) through this Zenoh endpoint")
        p.add_argument("--drone", default="sky1", help="drone id for the ground truth's keys (default sky1)")
        p.add_argument("--log-level", default="INFO")
        importlib.import_module(module).add_arguments(p)
    return top


def publish_truth(world: EmulatedWorld, endpoints: list[str], drone: str, stop: threading.Event,
                  rate_hz: float = 10.0) -> None:
    """Publishes the world's ground truth at ``rate_hz`` until ``stop`` (waits for the router as a service does)."""
    from shared.bus import Bus, StoppedWhileConnecting
    from shared.keys import Service, Topic
    from shared.messages import now_ns
    from shared.port import QoS

    try:
        with Bus(BusSettings(connect=endpoints), drone, Service.EMULATOR, "emulator", stop) as bus:
            truth = bus.publisher(Topic.SCENARIO, QoS.STATE)
            while not stop.wait(1.0 / rate_hz):
                truth.put(world.status(now_ns()))
    except StoppedWhileConnecting:
        pass


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    setup_logging(args.log_level)
    drone = check_id(args.drone, "drone id")
    module = importlib.import_module(EMULATORS[args.emulator][0])
    settings = WorldSettings(scenario=args.scenario, imagery=args.imagery, seed=args.seed, fps=args.fps,
                             battery_start_pct=args.battery)
    stop = stop_on_signals()
    world = module.make_world(settings, args)
    try:
        world.start()
        if args.connect:
            threading.Thread(target=publish_truth, args=(world, args.connect, drone, stop), name="ground-truth",
                             daemon=True).start()
        module.serve(args, world, stop)
    except OSError as exc:  # a port in use, an address not on this host
        print(f"skyhand emulate {args.emulator}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        stop.set()
        world.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
