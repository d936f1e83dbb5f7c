"""The simulated person who flies a scenario: watches the drone and shows gestures, as a human would.

Closed loop, judged from the drone's TRUE state (the person sees the drone, not its telemetry): for each
step the operator shows the step's gesture until its goal is met (takeoff: flying; land: landed; a move:
displacement along the step's axis since the step began ≥ distance - an anticipation margin, since a
person lets go a little early knowing the drone coasts; hover: shown for ``hold_s``), then holds an open
palm (``settle_gesture``) for a short pause so the drone settles, then goes on. If the drone makes no
progress for a few seconds the person shows the gesture again (a new showing: the camera picks another
photo); past a step's timeout the scenario has failed, and the person lowers the hand.

The hand is held beside the head, except that a person whose drone sits low lowers it into the camera's
view (a level camera on the ground at 2 m cannot see a head-high hand).

Pure logic: no clock, no threads; ``update`` is driven with the caller's time. Deterministic.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.drone_agent.sim.camera import CameraModel
from services.drone_agent.sim.imagery import Display
from services.drone_agent.sim.scenario import Scenario, Step
from services.drone_agent.vehicle import FlightState, VehicleState


class OperatorConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    # Before the first step a person raises an open hand to get the drone's attention; that also lets the
    # vision worker find the hand (and track it) before the first real command. None: hand down.
    start_delay_s: float = Field(2.0, ge=0.0)
    attention_gesture: str | None = "open_palm"
    settle_s: float = Field(1.5, ge=0.0)
    # Shown during the settling pause between steps. None lowers the hand instead: the commander then
    # stops a move with its implicit "hold" rather than an explicit "hover" command.
    settle_gesture: str | None = "open_palm"
    anticipation_m: float = Field(0.2, ge=0.0)
    stall_s: float = Field(3.0, gt=0.0)
    stall_progress_m: float = Field(0.05, gt=0.0)
    step_timeout_s: float = Field(30.0, gt=0.0)
    # Where the hand is held: beside the head, right hand (the operator's right is -y), a little forward.
    hand_height_m: float = 1.5
    hand_side_m: float = -0.25
    hand_forward_m: float = 0.15
    # A person whose drone sits low (on the ground at 2 m, say) squats, lowers the hand into its camera's
    # view and reaches toward it; the level camera sees ±26° vertically, so a head-high hand would be
    # above the frame of a drone on the floor.
    keep_hand_in_view: bool = True
    view_margin: float = Field(0.8, gt=0.0, le=1.0)  # fraction of the half field of view to stay within
    hand_reach_low_m: float = 0.45  # how far forward the hand is held when squatting fully
    hand_min_height_m: float = 0.35
    hand_max_height_m: float = 2.0
    camera: CameraModel = Field(default_factory=CameraModel)


Outcome = Literal["pending", "running", "done", "failed"]


class StepProgress(BaseModel):
    index: int
    command: str
    gesture: str
    outcome: Outcome = "pending"
    started_s: float | None = None
    goal_s: float | None = None  # when the goal was met
    ended_s: float | None = None  # after the settling pause
    reshows: int = 0
    start_position_m: tuple[float, float, float] | None = None
    goal_position_m: tuple[float, float, float] | None = None
    progress_m: float = 0.0  # displacement along the axis (moves) or seconds held (hover)


class ScenarioProgress(BaseModel):
    """``done`` means the operator has finished, successfully or not; ``failed`` says which."""

    scenario: str
    step_index: int = 0
    phase: Literal["waiting", "showing", "settling", "finished"] = "waiting"
    done: bool = False
    failed: bool = False
    reason: str = ""
    started_s: float | None = None
    finished_s: float | None = None
    steps: list[StepProgress]

    @property
    def succeeded(self) -> bool:
        return self.done and not self.failed


class ScenarioOperator:
    def __init__(self, scenario: Scenario, config: OperatorConfig | None = None) -> None:
        self.scenario = scenario
        self.config = config or OperatorConfig()
        self._progress = ScenarioProgress(
            scenario=scenario.name,
            steps=[StepProgress(index=i, command=s.command, gesture=s.gesture)
                   for i, s in enumerate(scenario.steps)],
        )
        self._show_id = 0
        self._phase_t = 0.0
        self._best = -math.inf
        self._best_t = 0.0
        self._display = Display(hand_m=self._default_hand())

    @property
    def progress(self) -> ScenarioProgress:
        """A snapshot (a copy: later updates do not change it)."""
        return self._progress.model_copy(deep=True)

    @property
    def display(self) -> Display:
        return self._display

    def update(self, t_s: float, vehicle_state: VehicleState) -> Display:
        """What the operator shows at time ``t_s`` given the drone's true state. Call at the frame rate or
        faster; ``t_s`` must not go backwards."""
        p = self._progress
        if p.started_s is None:
            p.started_s = t_s
            self._phase_t = t_s
        if p.phase == "waiting" and t_s - self._phase_t >= self.config.start_delay_s:
            self._begin_step(0, t_s, vehicle_state)
        if p.phase == "showing":
            self._check_goal(t_s, vehicle_state)
        if p.phase == "settling" and t_s - self._phase_t >= self.config.settle_s:
            self._end_step(t_s, vehicle_state)

        gesture: str | None = None
        if p.phase == "waiting":
            gesture = self.config.attention_gesture
        elif p.phase == "showing":
            gesture = self.scenario.steps[p.step_index].gesture
        elif p.phase == "settling":
            gesture = self.config.settle_gesture
        self._display = Display(gesture=gesture, show_id=self._show_id, hand_m=self._hand(vehicle_state),
                                step_index=None if p.phase in ("waiting", "finished") else p.step_index)
        return self._display

    # ------------------------------------------------------------------ steps
    def _begin_step(self, index: int, t_s: float, state: VehicleState) -> None:
        p = self._progress
        p.step_index, p.phase = index, "showing"
        rec = p.steps[index]
        rec.outcome, rec.started_s, rec.start_position_m = "running", t_s, state.position_m
        self._phase_t = t_s
        self._best, self._best_t = -math.inf, t_s
        self._show_id += 1

    def _end_step(self, t_s: float, state: VehicleState) -> None:
        p = self._progress
        rec = p.steps[p.step_index]
        rec.ended_s = t_s
        if p.step_index + 1 < len(p.steps):
            self._begin_step(p.step_index + 1, t_s, state)
        else:
            p.phase, p.done, p.finished_s = "finished", True, t_s

    def _fail(self, t_s: float, reason: str) -> None:
        p = self._progress
        rec = p.steps[p.step_index]
        rec.outcome, rec.ended_s = "failed", t_s
        p.phase, p.done, p.failed, p.finished_s = "finished", True, True, t_s
        p.reason = f"step {p.step_index} ({self.scenario.steps[p.step_index].describe()}): {reason}"

    def _check_goal(self, t_s: float, state: VehicleState) -> None:
        p = self._progress
        step = self.scenario.steps[p.step_index]
        rec = p.steps[p.step_index]
        elapsed = t_s - (rec.started_s or t_s)
        met, progress, failure = self._goal(step, rec, elapsed, state)
        rec.progress_m = progress
        if failure:
            self._fail(t_s, failure)
            return
        if met:
            rec.outcome, rec.goal_s, rec.goal_position_m = "done", t_s, state.position_m
            self._phase_t = t_s
            if step.command == "land" or p.step_index + 1 == len(p.steps):
                # Nothing to settle after a landing: the person just lowers the hand.
                self._end_step(t_s, state)
            else:
                p.phase = "settling"
                self._show_id += 1
            return
        if step.command not in ("takeoff", "land") and state.flight_state is FlightState.LANDED:
            self._fail(t_s, "the drone landed on its own")
            return
        timeout = step.timeout_s or self.config.step_timeout_s
        if elapsed > timeout:
            self._fail(t_s, f"timed out after {timeout:g} s (progress {progress:.2f}, "
                            f"drone {state.flight_state} at {tuple(round(v, 2) for v in state.position_m)})")
            return
        if step.command == "hover":
            return  # holding still is the point: there is no progress to stall
        if progress >= self._best + self.config.stall_progress_m or self._best == -math.inf:
            self._best, self._best_t = progress, t_s
        elif t_s - self._best_t >= self.config.stall_s:
            # No progress: show it again, as a person would, more clearly (the camera takes another photo).
            self._show_id += 1
            rec.reshows += 1
            self._best_t = t_s

    def _goal(self, step: Step, rec: StepProgress, elapsed: float,
              state: VehicleState) -> tuple[bool, float, str | None]:
        """(goal met, progress, failure) for ``step``; progress grows as the drone does what is asked."""
        pos = np.asarray(state.position_m)
        start = np.asarray(rec.start_position_m if rec.start_position_m is not None else state.position_m)
        fs = state.flight_state
        if step.command == "takeoff":
            rank = {FlightState.LANDED: 0.0, FlightState.TAKING_OFF: 1.0}.get(fs, 2.0)
            return fs is FlightState.FLYING, rank + float(pos[2]), None
        if step.command == "land":
            rank = 1.0 if fs in (FlightState.LANDING, FlightState.LANDED) else 0.0
            return fs is FlightState.LANDED, rank - float(pos[2]), None
        if step.command == "hover":
            assert step.hold_s is not None
            drift = float(np.linalg.norm(pos - start))
            if step.max_drift_m is not None and drift > step.max_drift_m:
                return False, elapsed, (f"drifted {drift:.2f} m (> {step.max_drift_m:g} m) while "
                                        f"{step.gesture} was shown")
            return elapsed >= step.hold_s, elapsed, None
        assert step.axis is not None and step.distance_m is not None
        along = float(np.dot(pos - start, np.asarray(step.axis)))
        # Never anticipate more than half the move: a short nudge still has to happen.
        margin = min(self.config.anticipation_m, 0.5 * step.distance_m)
        return along >= step.distance_m - margin, along, None

    # ------------------------------------------------------------------ hand
    def _default_hand(self) -> tuple[float, float, float]:
        c = self.config
        return (c.hand_forward_m, c.hand_side_m, c.hand_height_m)

    def _hand(self, state: VehicleState) -> tuple[float, float, float]:
        c = self.config
        x, y, z0 = self._default_hand()
        if not c.keep_hand_in_view:
            return (x, y, z0)
        cam = c.camera.position(state)
        z = z0
        for _ in range(2):  # the height allowed depends on how far forward the hand is, and back
            horizontal = math.hypot(cam[0] - x, cam[1] - y)
            reach = horizontal * math.tan(c.camera.vertical_half_fov_rad) * c.view_margin
            z = min(max(z0, cam[2] - reach), cam[2] + reach)
            z = min(max(z, c.hand_min_height_m), c.hand_max_height_m)
            squat = float(np.clip((z0 - z) / 0.6, 0.0, 1.0))  # 0.6 m lower is a full squat (camera.crouch_m)
            x = c.hand_forward_m + squat * (c.hand_reach_low_m - c.hand_forward_m)
        return (x, y, z)
