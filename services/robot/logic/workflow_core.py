"""The workflow's shared state: task state, clock, measured pose, events and the hold pose.

Every part of the workflow (perception trust, navigation, insertion, operator commands) reads the
same cycle: the time ``t`` (never going back), the tip position ``p`` and needle direction ``d``
measured this cycle, the pose history that pairs a perception with the pose at its capture, and
the task state.  ``WorkflowCore`` holds that state and the transitions all parts use:

* ``go``: enter a state, announce it as an event, and (outside the motion states) hold where
  the tip is now.  Holds tied to a state end with it: a hold for a late perception
  (``waiting``) and the insertion's hold for the retina to move back (``rpe_hold_since``).
* ``pause``: stop a motion and ask the operator, remembering the state to resume to.
* ``hold_for_late``: stand still where the tip is, in the same state, while a perception is late
  (``waits`` counts how often a trial did so).
* ``settled_at``: a waypoint counts as reached once the tip is within ``reach_tol_m`` of it and
  slower than ``settle_speed_m_s``.

Events are kept until an output has delivered them (``delivered``), so an event emitted between
cycles (a command handled outside ``step``) reaches the next output.
"""

from __future__ import annotations

import enum
from typing import cast

import numpy as np

from services.robot.logic.kinematics import Kinematics
from services.robot.logic.settings import WorkflowSettings
from services.robot.logic.supervisor import PoseHistory
from services.robot.logic.types import CommandReply, Event, RobotState


class TaskState(str, enum.Enum):
    WAIT_ENTRY = "wait_entry"
    WAIT_MICROSCOPE_GOAL = "wait_microscope_goal"
    NAVIGATE = "navigate"
    WAIT_BSCAN_GOAL = "wait_bscan_goal"
    INSERT = "insert"
    INJECT = "inject"
    RETRACT = "retract"
    DONE = "done"
    PAUSED = "paused"
    ABORTED = "aborted"
    ESTOPPED = "estopped"


class NavPhase(str, enum.Enum):
    ALIGN = "align"
    LOWER = "lower"
    RECOVER = "recover"  # backing off along the axis to find the needle again in the microscope view


MOTION_STATES = (TaskState.NAVIGATE, TaskState.INSERT, TaskState.RETRACT)


class WorkflowCore:
    """State shared by the workflow's parts, and the transitions between task states."""

    def __init__(self, settings: WorkflowSettings, kinematics: Kinematics) -> None:
        self.s = settings
        self.kin = kinematics
        self.history = PoseHistory(settings.history_s)
        self.state = TaskState.WAIT_ENTRY
        self.p_rcm: np.ndarray | None = None
        self.message = "waiting for the needle to enter the eye"
        self.events: list[Event] = []
        self.delivered = 0  # events[:delivered] went out with the latest output
        self.t = 0.0
        self.t_last: float | None = None  # the previous step's time (for the time spent per state)
        self.robot: RobotState | None = None
        self.p: np.ndarray | None = None
        self.d: np.ndarray | None = None
        self.hold_p: np.ndarray | None = None  # where a holding robot keeps the tip, and the needle direction
        self.hold_d: np.ndarray | None = None
        self.paused_from: TaskState | None = None
        self.pause_reason = ""
        self.waiting: str | None = None  # holding still for a late perception (not a pause)
        self.rpe_hold_since: float | None = None  # inserting: holding since then for the retina to move back
        self.waits = 0  # how often this trial held for a late perception
        self.durations_s: dict[str, float] = {}
        self.recoveries: dict[str, int] = {}  # what the workflow recovered from by itself this trial, by kind

    def new_trial(self) -> None:
        self.durations_s = {}
        self.waiting = None
        self.waits = 0
        self.recoveries = {}

    def count(self, kind: str) -> None:
        self.recoveries[kind] = self.recoveries.get(kind, 0) + 1

    def begin_cycle(self, t: float, robot: RobotState) -> None:
        """Drop the delivered events, advance the clock, book the time spent, take the measured pose."""
        del self.events[: self.delivered]
        self.delivered = 0
        self.t = max(self.t, t)
        if self.t_last is not None:
            key = self.state.value
            self.durations_s[key] = self.durations_s.get(key, 0.0) + max(0.0, t - self.t_last)
        self.t_last = t
        self.robot = robot
        pose = self.kin.measured_cp(robot.q)
        self.p, self.d = pose.p, pose.d
        self.history.add(robot.t, self.p)
        if self.hold_p is None:
            self.hold_p, self.hold_d = self.p.copy(), self.d.copy()

    def event(self, kind: str, message: str, **data) -> None:
        self.events.append(Event(self.t, kind, message, data))

    def go(self, state: TaskState, message: str) -> None:
        prev = self.state
        self.state = state
        self.message = message
        self.waiting = None
        self.rpe_hold_since = None
        if state not in MOTION_STATES and self.p is not None:
            self.hold_p, self.hold_d = self.p.copy(), cast(np.ndarray, self.d).copy()  # set with p
        self.event("state", message, previous=prev.value, state=state.value)

    def reject(self, message: str) -> CommandReply:
        self.event("rejected", message)
        return CommandReply(False, message)

    def accept(self, message: str) -> CommandReply:
        self.event("accepted", message)
        return CommandReply(True, message)

    def pause(self, reason: str) -> None:
        self.paused_from = self.state
        self.pause_reason = reason
        self.go(TaskState.PAUSED, reason)
        self.event("paused", reason, resume_to=self.paused_from.value)

    def hold_for_late(self, reason: str | None) -> bool:
        """Hold (or stop holding) for a late perception; True while holding."""
        if reason is None:
            if self.waiting is not None:
                self.waiting = None
                self.message = "fresh perception; moving on"
                self.event("info", self.message)
            return False
        if self.waiting is None:
            self.waits += 1
            self.hold_p, self.hold_d = cast(np.ndarray, self.p).copy(), cast(np.ndarray, self.d).copy()
            self.event("wait", reason)
        self.waiting = reason
        self.message = reason
        return True

    def settled_at(self, wp: np.ndarray) -> bool:
        nav = self.s.navigation
        return bool(np.linalg.norm(self.p - wp) <= nav.reach_tol_m and self.history.speed() <= nav.settle_speed_m_s)
