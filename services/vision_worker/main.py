"""Vision worker: frames in, one gesture message per processed frame out. Run as many as you like."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from services.vision_worker.pipeline import HandPipeline
from services.vision_worker.pipeline_config import DEFAULT_PIPELINE, PipelineName
from services.vision_worker.sharding import ShardPlan
from services.vision_worker.worker import RecognitionWorker
from shared.bus import Bus
from shared.keys import Service, Topic
from shared.messages import DropCategory, Frame, Gesture, ModelUpdate, now_ns
from shared.port import MessageBus, QoS
from shared.service import ServiceContext

log = logging.getLogger("skyhand.vision_worker")
REPORT_EVERY_S = 10.0


class WorkerSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    hand_task: Path | None = None
    classifier: Path | None = None
    num_hands: int = Field(1, ge=1, le=4)
    pipeline: PipelineName = Field(
        DEFAULT_PIPELINE, description="recognition pipeline (services/vision_worker/pipeline_config.py)")
    roi_tracking: bool | None = Field(None, description="override the pipeline's ROI tracking (false: whole frame)")
    shard: Literal["auto", "all"] = "auto"
    peer_stall_s: float | None = Field(
        0.3, gt=0, description="a peer worker with no gesture for this long loses its share of the frames until it "
                               "answers again (null: only when its liveliness token goes)")
    max_frame_age_s: float = Field(0.5, gt=0)
    model_cache: Path | None = Field(None, description="where offered models are kept (default: a temp folder)")


Settings = WorkerSettings


def build_pipeline(settings: WorkerSettings) -> HandPipeline:
    changes = {} if settings.roi_tracking is None else {"roi_tracking": settings.roi_tracking}
    return HandPipeline.named(settings.pipeline, settings.hand_task, settings.classifier,
                              num_hands=settings.num_hands, **changes)


def run(ctx: ServiceContext, settings: WorkerSettings, stop: threading.Event) -> None:
    pipeline = build_pipeline(settings)  # first: a missing model stops the worker before it waits for a router
    with pipeline, Bus(ctx.bus, ctx.drone, Service.VISION_WORKER, ctx.instance, stop) as bus:
        serve(bus, settings, stop, pipeline)


def serve(bus: MessageBus, settings: WorkerSettings, stop: threading.Event, pipeline: HandPipeline) -> None:
    camera = bus.key(Topic.CAMERA)
    worker = RecognitionWorker(pipeline, bus.instance,
                               ShardPlan(bus.instance, settings.shard, stall_s=settings.peer_stall_s),
                               max_frame_age_s=settings.max_frame_age_s, model_cache=settings.model_cache,
                               reject=lambda reason: bus.drops.drop(camera, reason, DropCategory.MALFORMED))
    statuses = bus.publisher(Topic.MODEL_STATUS, QoS.COMMAND)
    bus.subscribe(Topic.MODEL, ModelUpdate, lambda update: statuses.put(worker.on_model(update)))
    bus.watch_alive(Service.VISION_WORKER, worker.shards.on_alive)
    bus.subscribe(Topic.GESTURE, Gesture, lambda gesture: worker.shards.on_result(gesture.worker))
    inbox = bus.latest(Topic.CAMERA, Frame)
    gestures = bus.publisher(Topic.GESTURE, QoS.STATE)
    log.info("vision worker %s for drone %s (model %s, shard %s)", bus.instance, bus.drone,
             pipeline.classifier.model_hash, settings.shard)
    last_report = time.monotonic()
    try:
        while not stop.is_set():
            frame = inbox.take(timeout_s=0.2)
            if frame is None:
                continue
            gesture = worker.on_frame(frame, now_ns())
            if gesture is not None:
                gestures.put(gesture)
            if time.monotonic() - last_report > REPORT_EVERY_S:
                log.info("%d frames processed, %d overwritten before processing, %d stale, peers %s",
                         worker.processed, inbox.overwritten, worker.stale, ",".join(worker.shards.peers))
                last_report = time.monotonic()
    finally:
        log.info("vision worker %s stopped after %d frames", bus.instance, worker.processed)
