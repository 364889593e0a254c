"""The robot-assisted baseline as a node: a simulated surgeon's hand steers the robot in steady-hand mode.

The paper compares its autonomous workflow with a person performing the same task in the
robot-assisted (cooperative, "steady-hand") mode.  ``AssistedNode`` runs that baseline with the
same bus shape as ``RobotNode``, so the lockstep runtime and the trials harness can swap one for
the other: it takes the latest ``TOOL_DETECTION`` / ``BSCAN_PERCEPTION`` (what the operator sees
on the screens), runs ``AssistedLoop`` (the surgeon's hand, given as ``hand``:
in the trials the simulated surgeon of ``eyesurg.sim.surgeon`` -> cooperative admittance controller
-> the same safety supervisor) and sends the supervised joint velocities to the driver.  It
publishes ``ROBOT_STATE``, ``ROBOT_COMMAND``, ``TASK_STATE``, ``SUPERVISOR_STOP`` and, when the
operator holds at the subretinal goal, a ``VOLUME_REQUEST`` (the insertion error is scored on a
C-scan, as in the autonomous mode).

Task states: ``wait_entry`` (until the sclera point is known: given, or ``confirm_entry``),
``wait_microscope_goal``, ``assist_navigate``, ``wait_bscan_goal``, ``assist_insert``,
``assist_hold``, ``assist_retract`` (after ``retract``), ``done``, and ``estopped`` while the
e-stop is latched.  Goals come from ``set_microscope_goal`` / ``set_bscan_goal`` or the ``GOAL``
queryable; operator actions from ``command`` or the ``OPERATOR`` topic.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from services.robot.logic import types as lt
from services.robot.logic.assisted import HandInput, OperatorPhase
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.loop import AssistedLoop, LoopOutput
from services.robot.logic.settings import RobotSettings
from services.robot.node import RobotNodeBase
from shared import messages as m
from shared.bus import BaseBus
from shared.devices import RobotDriver

_PHASE_STATE = {
    OperatorPhase.NAVIGATE: "assist_navigate",
    OperatorPhase.WAIT_GOAL: "wait_bscan_goal",
    OperatorPhase.INSERT: "assist_insert",
    OperatorPhase.HOLD: "assist_hold",
    OperatorPhase.RETRACT: "assist_retract",
    OperatorPhase.DONE: "done",
}
_WAITING = {
    "wait_entry": "operator: insert the needle through the sclera, then confirm entry",
    "wait_microscope_goal": "operator: click the goal in the microscope view",
    "wait_bscan_goal": "operator: click the subretinal goal in the B-scan",
    "assist_hold": "operator: inject, then retract",
    "estopped": "operator: check the robot and the eye, then reset the e-stop",
}
_MESSAGES = {
    "wait_entry": "robot-assisted mode: waiting for the needle to enter the eye",
    "wait_microscope_goal": "robot-assisted mode: sclera point recorded",
    "assist_navigate": "robot-assisted: the operator steers the needle to the microscope goal by hand",
    "wait_bscan_goal": "robot-assisted: the operator is above the goal",
    "assist_insert": "robot-assisted: the operator inserts the needle towards the subretinal goal",
    "assist_hold": "robot-assisted: the operator holds the needle at the goal",
    "assist_retract": "robot-assisted: the operator retracts the needle",
    "done": "robot-assisted: retracted; trial done",
}


class AssistedNode(RobotNodeBase):
    loop: AssistedLoop

    def __init__(
        self,
        bus: BaseBus,
        driver: RobotDriver,
        settings: RobotSettings | None = None,
        kinematics: Kinematics | None = None,
        *,
        hand: Callable[[RobotSettings, Kinematics], HandInput],
        p_rcm: np.ndarray | None = None,
        microscope_goal_px: tuple[float, float] | None = None,
        task_period_s: float = 0.1,
        entry_offset_m: float | None = None,
    ) -> None:
        self._p_rcm0 = p_rcm
        self._hand = hand
        self.goal_px: np.ndarray | None = None
        self.bscan_goal_px: np.ndarray | None = None
        self.durations_s: dict[str, float] = {}
        self.message = ""
        self._robot: lt.RobotState | None = None
        self._det: lt.MicroscopeDetection | None = None
        self._bscan: lt.BScanPerception | None = None
        self._last_state = ""
        self._last_t: float | None = None
        super().__init__(bus, driver, settings, kinematics, task_period_s=task_period_s, entry_offset_m=entry_offset_m)
        if microscope_goal_px is not None:
            self.set_microscope_goal(microscope_goal_px)

    def _make_loop(self) -> None:
        self.loop = AssistedLoop(self._hand(self.settings, self.kin), self._p_rcm0, self.settings, self.kin)

    # ---- state -------------------------------------------------------------------------------

    @property
    def state(self) -> str:
        with self.lock:
            if self.loop.supervisor.latched is not None:
                return "estopped"
            if self.loop.p_rcm is None:
                return "wait_entry"
            if self.goal_px is None:
                return "wait_microscope_goal"
            return _PHASE_STATE[self.loop.operator.phase]

    # ---- goals and operator actions ----------------------------------------------------------

    def set_microscope_goal(self, px: tuple[float, float] | np.ndarray) -> lt.CommandReply:
        """The microscope goal the operator steers to (accepted before and during navigation)."""
        with self.lock:
            st = self.state
            if st == "estopped":
                return self._reply(False, "e-stop engaged: goal refused until reset")
            if st not in ("wait_entry", "wait_microscope_goal", "assist_navigate"):
                return self._reply(False, f"a microscope goal is not accepted in state '{st}'")
            u, v = (float(px[0]), float(px[1]))
            w, h = self._det.image_size if self._det is not None else self.settings.workflow.microscope_size_px
            if not (math.isfinite(u) and math.isfinite(v) and 0.0 <= u < w and 0.0 <= v < h):
                return self._reply(False, f"microscope goal ({u:.1f}, {v:.1f}) px is outside the {w}x{h} image")
            self.goal_px = np.array([u, v])
            self.loop.set_microscope_goal((u, v))
            return self._reply(True, "microscope goal accepted; the operator navigates by hand")

    def set_bscan_goal(self, col: float, row: float) -> lt.CommandReply:
        """The subretinal goal the operator inserts to (accepted once the microscope goal is set)."""
        with self.lock:
            st = self.state
            if st == "estopped":
                return self._reply(False, "e-stop engaged: goal refused until reset")
            if st not in ("assist_navigate", "wait_bscan_goal"):
                return self._reply(False, f"a B-scan goal is not accepted in state '{st}'")
            col, row = float(col), float(row)
            b = self._bscan
            if b is not None:
                g = b.geometry
                if not (0.0 <= col < g.n_alines and 0.0 <= row < g.n_depth):
                    return self._reply(
                        False, f"B-scan goal ({col:.1f}, {row:.1f}) is outside the {g.n_alines}x{g.n_depth} B-scan"
                    )
                ilm, rpe = b.ilm_at(col), b.rpe_at(col)
                if ilm is not None and row <= ilm:
                    return self._reply(False, f"B-scan goal is above the ILM (row {row:.1f} <= {ilm:.1f})")
                if rpe is not None and row >= rpe:
                    return self._reply(False, f"B-scan goal is below the RPE (row {row:.1f} >= {rpe:.1f})")
            self.bscan_goal_px = np.array([col, row])
            self.loop.set_bscan_goal((col, row))
            return self._reply(True, "B-scan goal accepted; the operator inserts by hand")

    def command(self, action: str, note: str = "") -> lt.CommandReply:
        """An operator action: ``confirm_entry``, ``retract`` or ``reset`` (the others have no
        meaning while a person holds the tool)."""
        with self.lock:
            st = self.state
            if action == "reset":
                if not self.loop.reset(self.bus.clock.now()):
                    return self._reply(False, "reset only clears an engaged e-stop")
                return self._reply(True, "e-stop reset")
            if st == "estopped":
                return self._reply(False, f"e-stop engaged: '{action}' refused until reset")
            if action == "confirm_entry":
                if self.loop.p_rcm is not None:
                    return self._reply(False, "the sclera entry point is already recorded")
                if self._robot is None:
                    return self._reply(False, "no robot state received yet")
                pose = self.kin.measured_cp(self._robot.q)
                self.loop.p_rcm = pose.p - self.entry_offset_m * pose.d
                return self._reply(True, "sclera entry point recorded")
            if action == "retract":
                if st not in ("assist_insert", "assist_hold"):
                    return self._reply(False, f"retract is not available in state '{st}'")
                self.loop.retract()
                return self._reply(True, "the operator retracts the needle")
            return self._reply(False, f"'{action}' is not available in robot-assisted mode")

    def _reply(self, ok: bool, message: str) -> lt.CommandReply:
        self.message = message
        return lt.CommandReply(ok, message)

    # ---- bus inputs (transport threads) ------------------------------------------------------

    def _apply_operator(self, msg: m.OperatorCommand) -> lt.CommandReply:
        reply = self.command(msg.action, msg.note)
        self._publish_task(force=True, message=reply.message)
        return reply

    def _on_estop(self, msg: m.EStop) -> None:
        if not msg.engaged:
            return  # releasing is an explicit 'reset' operator command
        n = self._halt(msg)
        with self.lock:
            self.loop.estop(self.bus.clock.now(), msg.reason or "operator e-stop")
        self._halt_latched(n)
        self._publish_task(force=True, message="e-stop engaged")

    def _on_goal(self, goal: m.Goal) -> m.GoalReply:
        if goal.view == "microscope":
            reply = self.set_microscope_goal(goal.px)
        elif goal.view == "bscan":
            reply = self.set_bscan_goal(float(goal.px[0]), float(goal.px[1]))
        else:
            return m.GoalReply(accepted=False, message=f"unknown view {goal.view!r}")
        self._publish_task(force=True, message=reply.message)
        return m.GoalReply(accepted=reply.accepted, message=reply.message)

    # ---- the control cycle -------------------------------------------------------------------

    def control_step(self) -> LoopOutput:
        now = self.bus.clock.now()
        det, bsc = self._read_inputs(now)
        with self.lock:
            seen = self._estops_seen
            before = self.state
            if self._last_t is not None:
                self.durations_s[before] = self.durations_s.get(before, 0.0) + max(0.0, now - self._last_t)
            self._last_t = now
            robot = self._measure(now)
            self._robot = robot
            if det is not None:
                self._det = det
            if bsc is not None:
                self._bscan = bsc
            out = self.loop.step(now, robot, det, bsc)
            after = self.state
        self._drive(out, robot, seen, "assist", self.loop.p_rcm)
        self.last_output = out
        self._publish(before, after)
        return out

    # ---- outputs -----------------------------------------------------------------------------

    def _publish(self, before: str, after: str) -> None:
        if after == "assist_hold" and before != "assist_hold":
            self._request_volume("assist-v")
        changed = after != self._last_state
        self._last_state = after
        self._publish_task(force=changed, message=_MESSAGES.get(after) if changed else None)

    def _publish_task(self, force: bool = False, message: str | None = None) -> None:
        now = self.bus.clock.now()
        if not force and now - self._last_task_t < self.task_period_s:
            return
        self._last_task_t = now
        with self.lock:
            st = self.state
            if message is not None:
                self.message = message
            op = self.last_output.operator if self.last_output is not None else None
            to_ilm = op.tip_to_ilm_m if op is not None and op.tip_to_ilm_m is not None else math.nan
            self.task_pub.put(
                m.TaskState(
                    state=st,
                    waiting_for=_WAITING.get(st, ""),
                    message=self.message or _MESSAGES.get(st, ""),
                    last_stop=self._last_stop_text,
                    microscope_goal_px=self.goal_px.copy() if self.goal_px is not None else np.full(2, np.nan),
                    bscan_goal_px=self.bscan_goal_px.copy() if self.bscan_goal_px is not None else np.full(2, np.nan),
                    tip_to_ilm_m=float(to_ilm),
                    durations_s=dict(self.durations_s),
                )
            )
