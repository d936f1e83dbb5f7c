"""Commander: gestures in, at most one flight command per decision slot out."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterable
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.commander.mapping import CommandSpec, load_map
from services.commander.policy import CommandPolicy, Order, RateLimiter
from services.commander.range_guard import RangeGuard
from services.commander.recovery import RangeRecovery, VehicleView
from services.commander.voting import Decision, DecisionWindow, Vote
from shared.bus import Bus, QoS
from shared.keys import Service, Topic
from shared.messages import Command, FlightState, Gesture, Telemetry, now_ns
from shared.service import ServiceContext
from shared.vocabulary import NON_COMMANDS, UNCLEAR

log = logging.getLogger("skyhand.commander")


class CommanderSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    slot_s: float = Field(1.0, gt=0.05, le=10.0, description="decision slot (the paper uses 1 s)")
    confidence_floor: float = Field(0.6, ge=0.0, le=1.0)
    min_share: float = Field(0.6, gt=0.0, le=1.0)
    near_share: float | None = Field(
        0.4, gt=0.0, le=1.0, description="share of a slot's frames that decides its only command while the "
        "operator is estimated within near_range_m (null: min_share everywhere)")
    near_range_m: float = Field(4.5, ge=0.0, description="the farthest the operator may be (median of the slot's "
                                "estimates) for near_share to apply")
    min_votes: int = Field(3, ge=1)
    early_stop_frames: int = Field(6, ge=0, description="frames without the moving gesture that stop a move "
                                   "before the slot ends (0: only at slot ends)")
    max_rate_hz: int = Field(10, ge=1, le=50)
    ttl_ms: int = Field(500, ge=50)
    max_gesture_age_s: float = Field(0.5, gt=0.0)
    map_path: Path | None = None
    max_range_m: float | None = Field(
        7.0, gt=0.0, description="refuse moves away from the operator once they are estimated this far away "
        "(the distance recognition still holds; docs/numbers.md); null: no limit")
    recover_after_s: float | None = Field(
        5.0, ge=0.0, description="fly back towards the operator once the drone is recover_beyond_m or more from "
        "them and no command has been understood for this long (docs/safety.md); null: never")
    recover_beyond_m: float = Field(7.0, gt=0.0, description="distance from the operator (the vehicle's position) "
                                    "at which an unclear spell starts the approach")
    recover_to_m: float = Field(4.5, gt=0.0, description="the approach ends (hold) within this distance")

    @model_validator(mode="after")
    def _near_share_not_above_min_share(self) -> CommanderSettings:
        if self.near_share is not None and self.near_share > self.min_share:
            raise ValueError(f"near_share ({self.near_share}) must not exceed min_share ({self.min_share})")
        return self

    @model_validator(mode="after")
    def _recovery_ends_nearer_than_it_starts(self) -> CommanderSettings:
        if self.recover_after_s is not None and self.recover_to_m >= self.recover_beyond_m:
            raise ValueError(f"recover_to_m ({self.recover_to_m}) must be below recover_beyond_m "
                             f"({self.recover_beyond_m})")
        return self

    def range_recovery(self, speed_mps: float) -> RangeRecovery | None:
        """The approach these settings describe (None: off), flying at the gesture map's speed."""
        if self.recover_after_s is None:
            return None
        return RangeRecovery(self.recover_beyond_m, self.recover_after_s, self.recover_to_m, speed_mps)

    def decision_window(self, non_commands: Iterable[str] = NON_COMMANDS) -> DecisionWindow:
        """The slot vote these settings describe; ``non_commands``: the gesture map's rejection list."""
        return DecisionWindow(self.confidence_floor, self.min_share, self.min_votes, near_share=self.near_share,
                              near_range_m=self.near_range_m, non_commands=non_commands)


Settings = CommanderSettings


def run(ctx: ServiceContext, settings: CommanderSettings, stop: threading.Event) -> None:
    gesture_map = load_map(settings.map_path)
    window = settings.decision_window(gesture_map.rejection)
    guard = RangeGuard(settings.max_range_m) if settings.max_range_m is not None else None
    policy = CommandPolicy(gesture_map, settings.slot_s, early_stop_frames=settings.early_stop_frames,
                           range_guard=guard)
    recovery = settings.range_recovery(gesture_map.speed_mps)
    limiter = RateLimiter(settings.max_rate_hz)
    lock = threading.Lock()
    flight_state = FlightState.LANDED
    vehicle: VehicleView | None = None
    stale = 0

    bus = Bus(ctx.bus, ctx.drone, Service.COMMANDER, ctx.instance, stop)

    publisher = bus.publisher(Topic.COMMAND, QoS.COMMAND)
    seq = 0
    slot = 0

    def send(spec: CommandSpec, duration_s: float, stamp_ns: int, gesture: str, votes: int,
             last_received_ns: int) -> None:
        nonlocal seq
        now = now_ns()
        if not limiter.allow(now):
            log.warning("rate cap %d/s reached: %s not sent", settings.max_rate_hz, spec.name)
            return
        publisher.put(Command(
            drone=ctx.drone, seq=seq, stamp_ns=stamp_ns or now, sender=ctx.instance, action=spec.action,
            name=spec.name, velocity_mps=spec.velocity_mps, duration_s=duration_s, ttl_ms=settings.ttl_ms,
            slot=slot, gesture=gesture, votes=votes, last_gesture_received_ns=last_received_ns,
            publish_ns=now_ns(),
        ))
        seq += 1

    def on_gesture(g: Gesture) -> None:
        nonlocal stale
        received = now_ns()
        if g.age_s(received) > settings.max_gesture_age_s:
            stale += 1
            return
        with lock:
            window.add(Vote(g.frame_seq, g.gesture, g.score, g.stamp_ns, received, g.operator_distance_max_m))
            if guard is not None:
                guard.observe(g.operator_distance_m)
            vote = g.gesture if g.score >= settings.confidence_floor else UNCLEAR
            early = policy.on_vote(vote)
            if early is not None:
                send(early, 0.0, g.stamp_ns, g.gesture, 0, received)
                log.info("slot %d: move let go of (%s) -> hold before the slot ends", slot, g.gesture)

    def on_telemetry(t: Telemetry) -> None:
        nonlocal flight_state, vehicle
        flight_state = t.flight_state
        vehicle = VehicleView(t.flight_state, t.position_m, overridden=bool(t.safety_override or t.failsafe))

    def recover(decision: Decision) -> Order | None:
        """The range recovery's order for this slot, if it has one (it then replaces the policy's)."""
        assert recovery is not None
        was_approaching = recovery.approaching
        commanded = decision.gesture is not None and gesture_map.command_for(decision.gesture, flight_state) is not None
        approach = recovery.on_slot(time.monotonic(), commanded, vehicle)
        distance = f"{vehicle.distance_m:.1f} m" if vehicle is not None else "?"
        if recovery.approaching and not was_approaching:
            log.warning("slot %d: no command understood for %g s with the drone %s from the operator: flying "
                        "towards them", slot, recovery.after_s, distance)
        elif was_approaching and not recovery.approaching:
            log.info("slot %d: approach ended %s from the operator (%s)", slot, distance,
                     "arrived" if approach is not None else "a command or the safety side took over")
        if approach is None:
            return None
        # No gesture asked for it: the command names none, and no frame's capture time.
        return Order(approach, settings.slot_s * policy.move_overlap if approach.is_move else 0.0,
                     Decision(None, 0, 0.0, 0.0, "range recovery"))

    bus.subscribe(Topic.GESTURE, Gesture, on_gesture)
    bus.subscribe(Topic.TELEMETRY, Telemetry, on_telemetry)
    log.info("commander %s for drone %s: %.2f s slots, map %s", ctx.instance, ctx.drone, settings.slot_s,
             settings.map_path or "default")
    next_slot = time.monotonic() + settings.slot_s
    refusing = False
    try:
        while not stop.wait(max(0.0, next_slot - time.monotonic())):
            next_slot += settings.slot_s
            with lock:
                slot += 1
                decision = window.close()
                order = policy.on_slot(decision, flight_state)
                log.debug("slot %d: %s (%s)", slot, decision.gesture, decision.reason)
                if policy.refusal is not None and not refusing:
                    log.warning("slot %d: %s", slot, policy.refusal)  # once per spell, not every slot
                refusing = policy.refusal is not None
                if recovery is not None:
                    order = recover(decision) or order
                if order is None:
                    continue
                send(order.spec, order.duration_s, order.decision.newest_stamp_ns, order.decision.gesture or "",
                     order.decision.votes, order.decision.last_received_ns)
            log.info("slot %d: %s -> %s (%d votes, %.0f%%)", slot, decision.gesture or "unclear",
                     order.spec.name, decision.votes, 100 * decision.share)
    finally:
        if stale:
            log.info("ignored %d stale gestures (older than %.2f s)", stale, settings.max_gesture_age_s)
        bus.close()
