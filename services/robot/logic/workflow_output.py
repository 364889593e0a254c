"""What the workflow reports each cycle: ``WorkflowOutput``, and what it waits for from the operator."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.robot.logic.types import CommandReply, Event, MotionTarget
from services.robot.logic.workflow_core import TaskState


@dataclass(frozen=True)
class WorkflowOutput:
    t: float
    state: TaskState
    phase: str  # navigation phase ("align"/"lower") or ""
    waiting_for: str  # what the workflow needs from the operator ("" while the robot works)
    message: str  # the latest human-readable status
    target: MotionTarget
    events: tuple[Event, ...]
    requires_microscope: bool  # supervisor: motion relies on microscope detections
    allow_below_ilm: bool  # supervisor: the tip may be inside the retina
    p_rcm: np.ndarray | None
    microscope_goal_px: np.ndarray | None
    bscan_goal_px: np.ndarray | None
    pixel_error_px: float | None
    tip_to_ilm_m: float | None
    tip_to_goal_m: float | None  # remaining insertion distance along the axis
    insertion_distance_m: float | None
    durations_s: dict[str, float] = field(default_factory=dict)
    recoveries: dict[str, int] = field(default_factory=dict)  # what the workflow recovered from, by kind
    jacobian_px_per_m: np.ndarray | None = None
    replies: tuple[CommandReply, ...] = ()  # one per command handled in this step, in order


# What the operator is asked for in each state that does not depend on the goals.
_ASKS = {
    TaskState.WAIT_ENTRY: "operator: insert the needle through the sclera, then confirm entry",
    TaskState.INJECT: "operator: inject, then retract",
    TaskState.DONE: "operator: new trial",
    TaskState.ABORTED: "operator: retract or start a new trial",
}


def waiting_for(
    state: TaskState, *, microscope_goal_set: bool, bscan_goal_set: bool, pause_reason: str, rcm_known: bool
) -> str:
    """What the workflow needs from the operator in ``state`` ("" while the robot works)."""
    if state in _ASKS:
        return _ASKS[state]
    if state is TaskState.WAIT_MICROSCOPE_GOAL:
        if microscope_goal_set:
            return "operator: start navigation"
        return "operator: click the goal in the microscope view"
    if state is TaskState.WAIT_BSCAN_GOAL:
        if bscan_goal_set:
            return "operator: start insertion"
        return "operator: click the subretinal goal in the B-scan"
    if state is TaskState.PAUSED:
        return f"operator: resume, retract or abort ({pause_reason})"
    if state is TaskState.ESTOPPED:
        if not rcm_known:  # the UI keys its button hints on these words: no 'entry' here
            return (
                "operator: check the robot and the eye, then reset the e-stop (the workflow restarts at needle "
                "insertion)"
            )
        return (
            "operator: check the robot and the eye, then reset the e-stop (the robot keeps holding; retract afterwards)"
        )
    return ""
