"""What every service's ``main`` shares: identity, logging, and a clean stop on SIGINT/SIGTERM."""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading

from pydantic import BaseModel, ConfigDict, Field

from shared.config import BusSettings


class ServiceContext(BaseModel):
    model_config = ConfigDict(extra="forbid")

    drone: str = "sky1"
    instance: str = Field(default_factory=lambda: f"{socket.gethostname().split('.')[0]}-{os.getpid()}")
    bus: BusSettings = Field(default_factory=BusSettings)


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", datefmt="%H:%M:%S")


class StopSignal(threading.Event):
    """Set by the first SIGINT/SIGTERM; ``again`` by the next, for a service that winds down (a drone agent landing
    its drone) to stop winding down."""

    def __init__(self) -> None:
        super().__init__()
        self.again = threading.Event()


def stop_on_signals() -> StopSignal:
    stop = StopSignal()

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            stop.again.set()
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop
