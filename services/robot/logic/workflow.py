"""The subretinal-injection workflow as a state machine (paper, Sec. III-IV).

States and what moves them on:

``wait_entry``            operator inserts the needle through the sclera, then ``confirm_entry``
                          (the sclera point is recorded: the tip, or ``shaft_offset_m`` behind it,
                          by default ``entry_offset_m``)
``wait_microscope_goal``  a click in the microscope view (validated), then ``start``
``navigate``              ``align``: 2D visual servoing in the robot's XY plane with the Broyden
                          image Jacobian, realigning whenever the pixel error exceeds 1 px
                          (until it is back under 1 px - ``realign_hysteresis_px``);
                          ``lower``: steps along -Z, each one sized from a B-scan captured after
                          the previous step settled, until the tip is 30 µm above the ILM point
                          below it (``hover_m``) and aligned
``wait_bscan_goal``       a click in the B-scan on the needle's axis, below the ILM and above the
                          RPE, then ``start``; insertion distance = tip-goal distance in the
                          B-scan, with lateral and depth pixel spacings
``insert``                along the needle axis by that distance (MPC insertion mode)
``inject``                hold for the injection; ``retract`` when done
``retract``               back along the axis past the insertion start point
``done``                  ``new_trial`` returns to ``wait_microscope_goal`` (sclera point kept)

``pause``/``resume`` in ``navigate``, ``insert`` and ``retract``; ``abort`` anywhere (hold);
``retract`` from any state with a recorded sclera point; ``estop`` anywhere, cleared only by
``reset`` (then ``aborted``).  When perception loses the needle, its confidence drops, or its
data is stale in a state that relies on it, the workflow pauses and asks the operator rather
than moving on bad data; a supervisor stop pauses it too.  Invalid goals and commands are
rejected with a message and change nothing.

Plain classes, deterministic: inputs are explicit and time-stamped (``t`` from the caller's
clock), outputs are the MPC's motion target, the state, what it waits for and events.

``Workflow`` is the façade over its parts, each in its own module:

``workflow_core``        the shared state (task state, clock, measured pose, events, hold pose) and
                         the transitions: go to a state, pause, hold for a late perception
``workflow_trust``       which detection and B-scan are trusted, and the age windows that hold the
                         motion or pause it
``workflow_navigation``  the microscope goal, align and lower phases, the navigation waypoint
``workflow_insertion``   the B-scan goal, insertion along the needle axis and retraction
``workflow_zoom``        a zoom the camera reports: goal, image Jacobian and motion check follow it
``workflow_commands``    operator commands and their checks (B-scan goals by ``shared.goals``)
``workflow_output``      ``WorkflowOutput`` and what the workflow asks of the operator
"""

from __future__ import annotations

from typing import cast

import numpy as np

from services.robot.logic.kinematics import Kinematics
from services.robot.logic.settings import WorkflowSettings
from services.robot.logic.types import (
    BScanPerception,
    CommandReply,
    MicroscopeDetection,
    MotionTarget,
    OperatorCommand,
    RobotState,
    Stop,
    StopCode,
)
from services.robot.logic.workflow_commands import Commands
from services.robot.logic.workflow_core import MOTION_STATES, NavPhase, TaskState, WorkflowCore
from services.robot.logic.workflow_hover import HoverTracker
from services.robot.logic.workflow_insertion import Insertion
from services.robot.logic.workflow_navigation import Navigation
from services.robot.logic.workflow_output import WorkflowOutput, waiting_for
from services.robot.logic.workflow_trust import PerceptionTrust
from services.robot.logic.workflow_zoom import ZoomFollower

__all__ = ["MOTION_STATES", "NavPhase", "TaskState", "Workflow", "WorkflowOutput"]


def _forward(part: str, name: str, doc: str) -> property:
    """An attribute of the façade that lives in one of its parts."""
    return property(
        lambda self: getattr(getattr(self, part), name),
        lambda self, value: setattr(getattr(self, part), name, value),
        doc=doc,
    )


class Workflow:
    """The workflow state machine: ``step`` once per control cycle, ``handle`` for a command between cycles."""

    s = _forward("core", "s", "the workflow's settings")
    kin = _forward("core", "kin", "the robot's kinematics")
    history = _forward("core", "history", "measured tip positions, to pair a perception with its capture pose")
    state = _forward("core", "state", "the task state")
    message = _forward("core", "message", "the latest human-readable status")
    p_rcm = _forward("core", "p_rcm", "the recorded sclera entry point (None before confirm_entry)")
    waits = _forward("core", "waits", "how often this trial held for a late perception")
    durations_s = _forward("core", "durations_s", "time spent per state in this trial")
    servo = _forward("nav", "servo", "the visual servo and its image Jacobian")
    phase = _forward("nav", "phase", "the navigation phase (None outside navigation)")
    goal_px = _forward("nav", "goal_px", "the microscope goal pixel")
    bscan_goal = _forward("insertion", "bscan_goal", "the B-scan goal (column, row)")
    insertion_distance_m = _forward("insertion", "distance_m", "how far to insert along the needle axis")

    def __init__(self, settings: WorkflowSettings | None = None, kinematics: Kinematics | None = None) -> None:
        self.core = WorkflowCore(settings or WorkflowSettings(), kinematics or Kinematics())
        self.trust = PerceptionTrust(self.core)
        self.nav = Navigation(self.core, self.trust)
        self.insertion = Insertion(self.core, self.trust)
        self.commands = Commands(self.core, self.trust, self.nav, self.insertion)
        self.trust.jacobian = lambda: self.nav.servo.jacobian.J
        self.zoom = ZoomFollower(self.core, self.trust, self.nav)
        self.hover = HoverTracker(self.core, self.trust)
        self._replies: list[CommandReply] = []

    # ---- inputs ------------------------------------------------------------------------------

    def handle(self, cmd: OperatorCommand) -> CommandReply:
        """Apply one operator command now; invalid ones are rejected and change nothing."""
        return self.commands.handle(cmd)

    def notify_stop(self, stop: Stop) -> None:
        """A supervisor stop: pause a moving workflow (or mark the e-stop) so it asks the operator."""
        core = self.core
        core.t = max(core.t, stop.t)
        if stop.code is StopCode.ESTOP:
            if core.state is not TaskState.ESTOPPED:
                core.paused_from = None
                core.go(TaskState.ESTOPPED, stop.message)
            return
        if core.state in MOTION_STATES:
            core.pause(f"supervisor stop {stop.code.value}: {stop.message}")
        elif core.state is TaskState.WAIT_BSCAN_GOAL:
            self.hover.stop()

    def step(
        self,
        t: float,
        robot: RobotState,
        detection: MicroscopeDetection | None = None,
        bscan: BScanPerception | None = None,
        commands: tuple[OperatorCommand, ...] | list = (),
    ) -> WorkflowOutput:
        """One cycle: take the new inputs (``None``: nothing new), apply ``commands``, advance."""
        self.core.begin_cycle(t, robot)
        if detection is not None:
            self.zoom.follow(detection)
            if detection.from_bscan:
                self.core.count("tip_from_bscan")
        new_det, new_bscan = self.trust.take(detection, bscan)
        self._replies = [self.handle(cmd) for cmd in commands]
        state = self.core.state
        if state is TaskState.NAVIGATE:
            self.nav.step(new_det, new_bscan)
        elif state is TaskState.INSERT:
            self.insertion.step()
        elif state is TaskState.INJECT:
            self.insertion.inject_step()
        elif state is TaskState.RETRACT:
            self.insertion.retract_step()
        if self.core.state is TaskState.WAIT_BSCAN_GOAL:
            self.hover.step(new_bscan)
        else:
            self.hover.reset()
        return self.output(mark_delivered=True)

    # ---- outputs -----------------------------------------------------------------------------

    def _target(self) -> MotionTarget:
        core, st = self.core, self.core.state
        if core.waiting is not None:
            return MotionTarget.hold(cast(np.ndarray, core.hold_p), core.p_rcm, direction=core.hold_d)
        if st is TaskState.NAVIGATE:
            return self.nav.target()
        if st is TaskState.INSERT or (st is TaskState.INJECT and self.insertion.moves_while_injecting()):
            return self.insertion.insert_target()
        if st is TaskState.RETRACT:
            return self.insertion.retract_target()
        hover = self.hover.target() if st is TaskState.WAIT_BSCAN_GOAL else None
        if hover is not None:
            return hover
        return MotionTarget.hold(cast(np.ndarray, core.hold_p), core.p_rcm, direction=core.hold_d)

    def output(self, mark_delivered: bool = False) -> WorkflowOutput:
        """The current outputs; events: those of the latest step plus any emitted since.

        ``step`` (and the loop, after a supervisor stop) marks the events it returns as delivered,
        so the next step does not repeat them; any other caller just looks.
        """
        core, nav, ins, b = self.core, self.nav, self.insertion, self.trust.bscan
        if mark_delivered:
            core.delivered = len(core.events)
        st = core.state
        inside = st in (TaskState.INSERT, TaskState.INJECT, TaskState.RETRACT) or ins.inserted
        to_ilm = b.tip_to_ilm_m() if b is not None else None
        return WorkflowOutput(
            t=core.t,
            state=st,
            phase=nav.phase.value if (st is TaskState.NAVIGATE and nav.phase is not None) else "",
            waiting_for=waiting_for(
                st,
                microscope_goal_set=nav.goal_px is not None,
                bscan_goal_set=ins.bscan_goal is not None,
                pause_reason=core.pause_reason,
                rcm_known=core.p_rcm is not None,
            ),
            message=core.message,
            target=self._target(),
            events=tuple(core.events),
            # Backing off to look again is no visual servoing (the depth guard still judges every motion).
            requires_microscope=st is TaskState.NAVIGATE and core.waiting is None and nav.phase is not NavPhase.RECOVER,
            allow_below_ilm=bool(inside),
            p_rcm=None if core.p_rcm is None else core.p_rcm.copy(),
            microscope_goal_px=None if nav.goal_px is None else nav.goal_px.copy(),
            bscan_goal_px=None if ins.bscan_goal is None else ins.bscan_goal.copy(),
            pixel_error_px=nav.err_px,
            tip_to_ilm_m=to_ilm,
            tip_to_goal_m=ins.remaining() if st is TaskState.INSERT else None,
            insertion_distance_m=ins.distance_m,
            durations_s=dict(core.durations_s),
            recoveries=dict(core.recoveries),
            jacobian_px_per_m=nav.servo.jacobian.J.copy(),
            replies=tuple(self._replies),
        )
