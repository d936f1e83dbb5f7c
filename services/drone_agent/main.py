"""Drone agent: the light process beside the vehicle.

Publishes camera frames (JPEG) and telemetry, executes commands through the CommandExecutor, which
lets the safety monitor and the onboard failsafes override everything.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Literal

import cv2
from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.executor import CommandExecutor, ExecutorSettings
from shared.bus import Bus, QoS
from shared.keys import Service, Topic
from shared.messages import Command, CommandAck, Frame, Safety, ScenarioStatus, Telemetry, now_ns
from shared.safety import SafetyLevel
from shared.service import ServiceContext

log = logging.getLogger("skyhand.drone_agent")


class AgentSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    vehicle: Literal["sim"] = "sim"
    scenario: str = "square"
    fps: float = Field(30.0, gt=0, le=60)
    jpeg_quality: int = Field(80, ge=30, le=100)
    telemetry_hz: float = Field(10.0, gt=0, le=100)
    imagery: Literal["auto", "photos", "landmark-templates"] = "auto"
    seed: int = 0
    executor: ExecutorSettings = Field(default_factory=ExecutorSettings)


Settings = AgentSettings


def run(ctx: ServiceContext, settings: AgentSettings, stop: threading.Event) -> None:
    from services.drone_agent.sim.world import SimWorld  # the only backend so far

    world = SimWorld.from_scenario(settings.scenario, fps=settings.fps, seed=settings.seed,
                                   imagery=settings.imagery)
    vehicle, camera = world.vehicle, world.camera
    executor = CommandExecutor(vehicle, settings.executor)
    lock = threading.Lock()
    bus = Bus(ctx.bus, ctx.drone, Service.DRONE_AGENT, ctx.instance, stop)
    # The simulated clock starts once the bus is up: waiting for a router must not drain the battery.
    vehicle.start()
    frames = bus.publisher(Topic.CAMERA, QoS.FRAME)
    telemetry = bus.publisher(Topic.TELEMETRY, QoS.STATE)
    acks = bus.publisher(Topic.COMMAND_ACK, QoS.COMMAND)
    scenario = bus.publisher(Topic.SCENARIO, QoS.STATE)

    def on_command(cmd: Command) -> None:
        received = now_ns()
        with lock:
            verdict = executor.on_command(cmd, received)
        log.info("command %s from %s: %s%s", cmd.name, cmd.sender, "done" if verdict.accepted else "refused",
                 f" ({verdict.reason})" if verdict.reason else "")
        acks.put(CommandAck(stamp_ns=cmd.stamp_ns, command_seq=cmd.seq, command_sender=cmd.sender, name=cmd.name,
                            result=verdict.result, fault=verdict.fault, reason=verdict.reason,
                            command_publish_ns=cmd.publish_ns, received_ns=received))

    def on_safety(msg: Safety) -> None:
        with lock:
            executor.on_safety(msg.level, msg.reason, now_ns(), msg.fault)

    bus.subscribe(Topic.COMMAND, Command, on_command)
    bus.subscribe(Topic.SAFETY, Safety, on_safety)

    def camera_loop() -> None:
        params = [int(cv2.IMWRITE_JPEG_QUALITY), settings.jpeg_quality]
        period = 1.0 / settings.fps
        next_at = time.monotonic()
        while not stop.is_set():
            next_at += period
            with lock:
                world.tick(time.monotonic())
            image = camera.read()
            if image is not None:
                ok, jpeg = cv2.imencode(".jpg", image.bgr, params)
                if ok:
                    h, w = image.bgr.shape[:2]
                    frames.put(Frame(stamp_ns=image.capture_ns, width=w, height=h, jpeg=jpeg.tobytes(),
                                     publish_ns=now_ns(), landmarks_px=image.synthetic_landmarks,
                                     hfov_deg=camera.hfov_deg))
            delay = next_at - time.monotonic()
            if delay < -period:  # fell behind: skip frames rather than bursting
                next_at = time.monotonic()
            stop.wait(max(0.0, delay))

    camera_thread = threading.Thread(target=camera_loop, name="camera", daemon=True)
    camera_thread.start()
    log.info("drone agent %s: drone %s, %s vehicle, scenario %s, %s imagery, %.0f fps", ctx.instance,
             ctx.drone, settings.vehicle, settings.scenario, world.imagery, settings.fps)
    period = 1.0 / settings.telemetry_hz
    try:
        while not stop.wait(period):
            now = now_ns()
            with lock:
                executor.tick(now)
                state = vehicle.state()
                progress = world.operator.progress
            overridden = executor.safety_level is not SafetyLevel.NOMINAL
            telemetry.put(Telemetry(
                stamp_ns=now, flight_state=state.flight_state, position_m=state.position_m,
                velocity_mps=state.velocity_mps, yaw_rad=state.yaw_rad, battery_pct=state.battery_pct,
                home_m=state.home_m, distance_to_operator_m=math.dist(state.position_m[:2], (0.0, 0.0)),
                active_action=executor.active_action,
                safety_override=executor.safety_level if overridden else None,
                safety_fault=executor.safety_fault if overridden else None,
                failsafe=executor.failsafe, failsafe_reason=executor.failsafe_reason, vehicle=settings.vehicle,
            ))
            scenario.put(ScenarioStatus(stamp_ns=now, scenario=world.scenario.name, step=progress.step_index,
                                        done=progress.done, failed=progress.reason if progress.failed else None,
                                        imagery=world.imagery))
    finally:
        stop.set()
        camera_thread.join(timeout=2.0)
        vehicle.close()
        bus.close()
