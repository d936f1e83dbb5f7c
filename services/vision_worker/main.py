"""Vision worker: frames in, one gesture message per processed frame out. Run as many as you like."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from services.vision_worker import ranging
from services.vision_worker.classifier import ModelError
from services.vision_worker.model_swap import load_offered
from services.vision_worker.pipeline import FrameDecodeError, HandPipeline
from services.vision_worker.pipeline_config import DEFAULT_PIPELINE, PipelineName, pipeline_options
from services.vision_worker.sharding import ShardPlan
from shared.bus import Bus, QoS
from shared.config import models_dir
from shared.keys import Service, Topic
from shared.messages import Frame, Gesture, Hand, ModelStatus, ModelUpdate, now_ns
from shared.service import ServiceContext

log = logging.getLogger("skyhand.vision_worker")


class WorkerSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    hand_task: Path | None = None
    classifier: Path | None = None
    num_hands: int = Field(1, ge=1, le=4)
    pipeline: PipelineName = Field(
        DEFAULT_PIPELINE, description="recognition pipeline (services/vision_worker/pipeline_config.py)")
    roi_tracking: bool | None = Field(None, description="override the pipeline's ROI tracking (false: whole frame)")
    shard: Literal["auto", "all"] = "auto"
    max_frame_age_s: float = Field(0.5, gt=0)
    model_cache: Path | None = Field(None, description="where offered models are kept (default: a temp folder)")


Settings = WorkerSettings


def build_pipeline(settings: WorkerSettings) -> HandPipeline:
    from services.vision_worker.classifier import GestureClassifier

    models = models_dir()
    task = settings.hand_task or models / "hand_landmarker.task"
    if not task.is_file():
        raise FileNotFoundError(f"hand landmarker bundle not found: {task} (run `make models`)")
    classifier = GestureClassifier(settings.classifier or models / "gesture_classifier.onnx")
    options = pipeline_options(settings.pipeline)
    if settings.roi_tracking is not None:
        options["roi_tracking"] = settings.roi_tracking
    return HandPipeline(task, classifier, num_hands=settings.num_hands, **options)


def run(ctx: ServiceContext, settings: WorkerSettings, stop: threading.Event) -> None:
    pipeline = build_pipeline(settings)  # first: a missing model stops the worker before it waits for a router
    try:
        serve(ctx, settings, stop, pipeline)
    finally:
        pipeline.close()


def serve(ctx: ServiceContext, settings: WorkerSettings, stop: threading.Event, pipeline: HandPipeline) -> None:
    bus = Bus(ctx.bus, ctx.drone, Service.VISION_WORKER, ctx.instance, stop)
    statuses = bus.publisher(Topic.MODEL_STATUS, QoS.COMMAND)
    status_seq = 0

    def on_model(update: ModelUpdate) -> None:
        nonlocal status_seq
        try:
            classifier = load_offered(update, keep_dir=settings.model_cache)
        except ModelError as exc:
            accepted, reason = False, str(exc)
            log.error("refused the offered model %s: %s (keeping %s)", update.sha256[:12], exc,
                      pipeline.classifier.model_hash)
        else:
            # The pipeline reads its classifier once per frame, so swapping the reference is enough.
            pipeline.classifier = classifier
            accepted, reason = True, ""
            log.info("now using model %s (labels %s)", classifier.model_hash, ", ".join(classifier.labels))
        statuses.put(ModelStatus(drone=ctx.drone, seq=status_seq, stamp_ns=now_ns(), sender=ctx.instance,
                                 worker=ctx.instance, offered_sha256=update.sha256, accepted=accepted,
                                 reason=reason, model_hash=pipeline.classifier.model_hash))
        status_seq += 1

    bus.subscribe(Topic.MODEL, ModelUpdate, on_model)
    shards = ShardPlan(ctx.instance, settings.shard)
    bus.watch_alive(Service.VISION_WORKER, shards.on_alive)
    inbox = bus.latest(Topic.CAMERA, Frame)
    gestures = bus.publisher(Topic.GESTURE, QoS.STATE)
    log.info("vision worker %s for drone %s (model %s, shard %s)", ctx.instance, ctx.drone,
             pipeline.classifier.model_hash, settings.shard)
    seq = processed = stale = 0
    last_report = time.monotonic()
    try:
        while not stop.is_set():
            frame = inbox.take(timeout_s=0.2)
            if frame is None or not shards.mine(frame.seq):
                continue
            received = now_ns()
            if frame.age_s(received) > settings.max_frame_age_s:
                stale += 1
                continue
            try:
                if frame.landmarks_px is not None:
                    result = pipeline.process_landmarks(frame.landmarks_px, (frame.width, frame.height))
                else:
                    result = pipeline.process_jpeg(frame.jpeg)
            except FrameDecodeError as exc:
                bus.drops.drop(bus.key(Topic.CAMERA), str(exc))
                continue
            distance = farthest = None
            if result.hands:
                distance = ranging.hand_distance_m(result.hands[0], frame.width, frame.hfov_deg)
                farthest = ranging.hand_distance_m(result.hands[0], frame.width, frame.hfov_deg, as_open_hand=True)
            hands = [Hand(gesture=h.gesture, score=h.score, handedness=h.handedness, box_px=h.box_px,
                          landmarks=h.landmarks) for h in result.hands]
            gestures.put(Gesture(
                drone=ctx.drone, seq=seq, stamp_ns=frame.stamp_ns, sender=ctx.instance, frame_seq=frame.seq,
                gesture=result.gesture, score=result.score, hands=hands, frame_publish_ns=frame.publish_ns,
                received_ns=received, publish_ns=now_ns(), timings_ms=result.timings_ms, worker=ctx.instance,
                model_hash=pipeline.classifier.model_hash,
                operator_distance_m=round(distance, 2) if distance is not None else None,
                operator_distance_max_m=round(farthest, 2) if farthest is not None else None,
            ))
            seq += 1
            processed += 1
            if time.monotonic() - last_report > 10:
                log.info("%d frames processed, %d overwritten before processing, %d stale, peers %s",
                         processed, inbox.overwritten, stale, ",".join(shards.peers))
                last_report = time.monotonic()
    finally:
        bus.close()
        log.info("vision worker %s stopped after %d frames", ctx.instance, processed)
