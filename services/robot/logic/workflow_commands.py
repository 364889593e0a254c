"""Operator commands: entry, goals, start/pause/resume, abort, retract, e-stop and reset, new trial.

Each command is applied at once and answered with a ``CommandReply``; one that is invalid in the
current state, or whose goal breaks a rule, is rejected with the reason and changes nothing.

* ``estop`` is accepted in any state and latches ``estopped``; ``reset`` clears only that, to
  ``wait_entry`` (no sclera point yet) or ``aborted`` (the robot keeps holding).  Every other
  command is refused while e-stopped, and before the first robot state.
* ``confirm_entry`` records the sclera point: the tip, or ``shaft_offset_m`` behind it along the
  shaft (by default ``entry_offset_m``).
* A microscope goal must be a finite pixel inside the image; given while navigating, it replaces
  the goal and realigns.  A B-scan goal is judged on the newest trusted B-scan by the rules of
  ``shared.goals`` (the ones the gateway checks too); its tip-goal distance is the insertion
  distance.  With ``auto_start`` an accepted goal starts its phase at once.
* ``start`` and ``resume`` of a navigation or insertion need the newest perception they rely on
  to be trusted, except a navigation start while fresh detections do not see the tip: that one looks
  for it around the start (``workflow_recovery``); ``pause`` stops a moving state; ``abort`` holds; ``retract`` works from any
  state with a recorded sclera point; ``new_trial`` from ``done`` or ``aborted`` with the needle
  out returns to ``wait_microscope_goal`` (the sclera point kept).
"""

from __future__ import annotations

from typing import cast

import numpy as np

from services.robot.logic.types import BScanPerception, CommandKind, CommandReply, OperatorCommand
from services.robot.logic.workflow_core import MOTION_STATES, NavPhase, TaskState, WorkflowCore
from services.robot.logic.workflow_insertion import Insertion
from services.robot.logic.workflow_navigation import Navigation
from services.robot.logic.workflow_trust import PerceptionTrust
from shared.goals import check_bscan_goal


class Commands:
    """Applies operator commands to the workflow's parts."""

    # Commands that need a robot state and no e-stop, and the method that applies each.
    _HANDLERS = {
        CommandKind.CONFIRM_ENTRY: "_confirm_entry",
        CommandKind.MICROSCOPE_GOAL: "_microscope_goal",
        CommandKind.BSCAN_GOAL: "_bscan_goal",
        CommandKind.START: "_start",
        CommandKind.PAUSE: "_pause",
        CommandKind.RESUME: "_resume",
        CommandKind.ABORT: "_abort",
        CommandKind.RETRACT: "_retract",
        CommandKind.NEW_TRIAL: "_new_trial",
    }

    def __init__(self, core: WorkflowCore, trust: PerceptionTrust, nav: Navigation, insertion: Insertion) -> None:
        self.core = core
        self.trust = trust
        self.nav = nav
        self.insertion = insertion

    def new_trial(self) -> None:
        """Forget the goals and everything planned from them, and the motion check's reference detection and
        static spots (the needle was retracted; the microscope may have moved); the sclera point and the
        Jacobian stay."""
        self.trust.motion.reset()
        self.nav.new_trial()
        self.insertion.new_trial()
        self.core.new_trial()

    def handle(self, cmd: OperatorCommand) -> CommandReply:
        """Apply one operator command now; invalid ones are rejected and change nothing."""
        core = self.core
        core.t = max(core.t, cmd.received_t)
        k, st = cmd.kind, core.state
        if k is CommandKind.ESTOP:
            return self._estop(cmd)
        if k is CommandKind.RESET:
            return self._reset()
        if st is TaskState.ESTOPPED:
            return core.reject(f"e-stop engaged: '{k.value}' refused until reset")
        if core.robot is None:
            return core.reject("no robot state received yet")
        name = self._HANDLERS.get(k)
        if name is None:  # pragma: no cover
            return core.reject(f"unknown command {k!r}")
        return getattr(self, name)(cmd)

    def _estop(self, cmd: OperatorCommand) -> CommandReply:
        core = self.core
        if core.state is not TaskState.ESTOPPED:
            core.paused_from = None
            core.go(TaskState.ESTOPPED, f"e-stop engaged{': ' + cmd.note if cmd.note else ''}")
        return core.accept("e-stop engaged")

    def _reset(self) -> CommandReply:
        core = self.core
        if core.state is not TaskState.ESTOPPED:
            return core.reject("reset only clears an engaged e-stop")
        if core.p_rcm is None:
            core.go(TaskState.WAIT_ENTRY, "e-stop reset; waiting for the needle to enter the eye")
        else:
            core.go(TaskState.ABORTED, "e-stop reset; robot holding. Retract or start a new trial")
        return core.accept("e-stop reset")

    def _confirm_entry(self, cmd: OperatorCommand) -> CommandReply:
        core = self.core
        if core.state is not TaskState.WAIT_ENTRY:
            return core.reject("the sclera entry point is already recorded")
        off = float(core.s.entry_offset_m if cmd.shaft_offset_m is None else cmd.shaft_offset_m)
        if not (0.0 <= off < 0.05):
            return core.reject(f"shaft offset {off} m out of range [0, 0.05)")
        core.p_rcm = cast(np.ndarray, core.p) - off * cast(np.ndarray, core.d)  # handle(): a robot state came
        core.go(TaskState.WAIT_MICROSCOPE_GOAL, "sclera entry recorded; click the goal in the microscope view")
        return core.accept("sclera entry point recorded")

    def _microscope_goal(self, cmd: OperatorCommand) -> CommandReply:
        core, st = self.core, self.core.state
        if core.p_rcm is None:
            return core.reject("confirm the sclera entry first")
        if st not in (TaskState.WAIT_MICROSCOPE_GOAL, TaskState.NAVIGATE):
            return core.reject(f"a microscope goal is not accepted in state '{st.value}'")
        if cmd.px is None or len(cmd.px) != 2 or not np.all(np.isfinite(cmd.px)):
            return core.reject("microscope goal needs a finite (u, v) pixel")
        det = self.trust.det
        w, h = det.image_size if det is not None else core.s.microscope_size_px
        u, v = float(cmd.px[0]), float(cmd.px[1])
        if not (0.0 <= u < w and 0.0 <= v < h):
            return core.reject(f"microscope goal ({u:.1f}, {v:.1f}) px is outside the {w}x{h} image")
        self.nav.set_goal(u, v)
        core.event("goal", f"microscope goal ({u:.1f}, {v:.1f}) px", view="microscope", px=[u, v])
        if st is TaskState.NAVIGATE:
            self.nav.realign()
            return core.accept("microscope goal replaced; realigning")
        if core.s.auto_start:
            return self._start()
        core.message = "microscope goal set; press start to navigate"
        return core.accept("microscope goal accepted")

    def _bscan_goal(self, cmd: OperatorCommand) -> CommandReply:
        core = self.core
        if core.state is not TaskState.WAIT_BSCAN_GOAL:
            return core.reject(f"a B-scan goal is not accepted in state '{core.state.value}'")
        if cmd.px is None or len(cmd.px) != 2 or not np.all(np.isfinite(cmd.px)):
            return core.reject("B-scan goal needs a finite (column, row) pixel")
        problem = self.trust.bscan_problem(need_ilm=False)
        if problem is not None:
            return core.reject(f"cannot place a B-scan goal: {problem}")
        b, ins = cast(BScanPerception, self.trust.bscan), core.s.insertion  # no problem: a trusted B-scan
        g = b.geometry
        col, row = float(cmd.px[0]), float(cmd.px[1])
        check = check_bscan_goal(
            col,
            row,
            tip_px=b.tip_px,
            base_px=b.base_px,
            ilm_row=b.ilm_row,
            rpe_row=b.rpe_row,
            layer_valid=b.layer_valid,
            aline_spacing_m=g.aline_spacing_m,
            depth_spacing_m=g.depth_spacing_m,
            n_alines=g.n_alines,
            n_depth=g.n_depth,
            axis_tol_m=ins.goal_axis_tol_m,
            min_above_rpe_m=ins.goal_min_above_rpe_m,
            reach_cols=b.LAYER_REACH_COLS,
            min_support=b.LAYER_MIN_SUPPORT,
        )
        if not check.ok:
            return core.reject(check.message)
        distance = cast(float, check.distance_m)  # set when the check is ok
        self.insertion.set_goal(col, row, distance)
        core.event(
            "goal",
            f"B-scan goal ({col:.1f}, {row:.1f}); insertion {distance * 1e6:.0f} µm",
            view="bscan",
            px=[col, row],
            distance_m=distance,
        )
        if core.s.auto_start:
            return self._start()
        core.message = f"subretinal goal set ({distance * 1e6:.0f} µm); press start to insert"
        return core.accept("B-scan goal accepted")

    def _start(self, cmd: OperatorCommand | None = None) -> CommandReply:
        core, st = self.core, self.core.state
        if st is TaskState.WAIT_MICROSCOPE_GOAL:
            if self.nav.goal_px is None:
                return core.reject("click the goal in the microscope view first")
            problem = self.trust.detection_problem(strict=True)
            if problem is not None and self.trust.tip_unseen() and self.nav.recovery.search_available:
                core.go(TaskState.NAVIGATE, "navigating: looking for the needle")
                self.nav.begin_search(problem)
                return core.accept("navigation started: looking for the needle in the microscope view")
            if problem is not None:
                return core.reject(f"cannot start navigation: {problem}")
            self.nav.begin()
            core.go(TaskState.NAVIGATE, "navigating: aligning with the microscope goal")
            return core.accept("navigation started")
        if st is TaskState.WAIT_BSCAN_GOAL:
            ins = self.insertion
            if ins.bscan_goal is None or ins.distance_m is None:
                return core.reject("click the subretinal goal in the B-scan first")
            problem = self.trust.bscan_problem(need_ilm=False, strict=True)
            if problem is not None:
                return core.reject(f"cannot start insertion: {problem}")
            ins.begin()
            core.go(TaskState.INSERT, f"inserting {ins.distance_m * 1e6:.0f} µm along the needle axis")
            return core.accept("insertion started")
        return core.reject(f"nothing to start in state '{st.value}'")

    def _pause(self, cmd: OperatorCommand) -> CommandReply:
        core = self.core
        if core.state not in MOTION_STATES:
            return core.reject(f"nothing to pause in state '{core.state.value}'")
        core.pause(f"paused by the operator{': ' + cmd.note if cmd.note else ''}")
        return core.accept("paused")

    def _resume(self, cmd: OperatorCommand | None = None) -> CommandReply:
        core = self.core
        if core.state is not TaskState.PAUSED or core.paused_from is None:
            return core.reject(f"nothing to resume in state '{core.state.value}'")
        to = core.paused_from
        if to is TaskState.NAVIGATE:
            problem = self.trust.detection_problem(strict=True)
            if problem is None and self.nav.phase is NavPhase.LOWER:
                problem = self.trust.bscan_problem(strict=True)
            if problem is not None:
                return core.reject(f"cannot resume navigation: {problem}")
            self.nav.begin()
        elif to is TaskState.INSERT:
            problem = self.trust.bscan_problem(need_ilm=False, strict=True)
            if problem is not None:
                return core.reject(f"cannot resume insertion: {problem}")
        core.paused_from = None
        core.go(to, f"resumed: {to.value}")
        return core.accept("resumed")

    def _abort(self, cmd: OperatorCommand) -> CommandReply:
        core = self.core
        if core.state in (TaskState.ABORTED, TaskState.WAIT_ENTRY):
            return core.reject(f"nothing to abort in state '{core.state.value}'")
        core.paused_from = None
        core.go(TaskState.ABORTED, "aborted by the operator; robot holding. Retract or start a new trial")
        return core.accept("aborted")

    def _retract(self, cmd: OperatorCommand) -> CommandReply:
        core, st = self.core, self.core.state
        if core.p_rcm is None or st in (TaskState.WAIT_ENTRY, TaskState.RETRACT, TaskState.DONE):
            return core.reject(f"retract is not available in state '{st.value}'")
        if st is TaskState.PAUSED and core.paused_from is TaskState.RETRACT:
            return self._resume()
        dist = self.insertion.plan_retract()
        core.paused_from = None
        if dist > 0.0:
            core.go(TaskState.RETRACT, f"retracting {dist * 1e6:.0f} µm along the needle axis")
        else:
            clear = cast(float, self.trust.ilm_clearance(core.s.insertion.retract_ilm_age_s))  # 0 only if known
            core.go(TaskState.RETRACT, f"nothing to retract: the tip is {clear * 1e6:.0f} µm above the ILM already")
        return core.accept("retracting")

    def _new_trial(self, cmd: OperatorCommand) -> CommandReply:
        core = self.core
        if core.state not in (TaskState.DONE, TaskState.ABORTED):
            return core.reject(f"a new trial starts from 'done' or 'aborted', not '{core.state.value}'")
        if self.insertion.inserted:
            return core.reject("the needle is still inserted: retract first")
        self.new_trial()
        core.go(TaskState.WAIT_MICROSCOPE_GOAL, "new trial; click the goal in the microscope view")
        return core.accept("new trial")
