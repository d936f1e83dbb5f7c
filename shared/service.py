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


def stop_on_signals() -> threading.Event:
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop
