"""One control cycle, wired the same way in the Zenoh service and in the lockstep simulation.

``AutonomyLoop``: (a tip the microscope network lost, placed from the B-scan: ``tip_from_bscan``)
-> workflow -> MPC -> supervisor -> joint velocities; while the workflow holds
(waiting for the operator, paused, injecting) the command is zero velocity, ramped down by the
supervisor's acceleration clamp, and the MPC idles.  Supervisor stops pause the
workflow (an e-stop marks it e-stopped), the MPC is told what was actually sent, and e-stop and
reset reach both the workflow and the supervisor.  ``AssistedLoop``: the robot-assisted baseline,
the surgeon's hand (a ``HandInput``) -> cooperative controller -> the same supervisor.

The shell calls ``step`` at the control rate with whatever arrived since the last cycle (``None``
when nothing new) and sends ``LoopOutput.command.qdot`` to the driver's ``servo_jv``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.robot.logic.assisted import CooperativeController, HandInput, OperatorOutput
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.mpc import MPCController, MPCOutput
from services.robot.logic.settings import RobotSettings
from services.robot.logic.supervisor import Supervisor, SupervisorContext
from services.robot.logic.tip_from_bscan import TipFromBScan
from services.robot.logic.types import (
    BScanPerception,
    CommandKind,
    CommandReply,
    JointVelocityCommand,
    MicroscopeDetection,
    MotionMode,
    OperatorCommand,
    RobotState,
    Stop,
)
from services.robot.logic.workflow import TaskState, Workflow, WorkflowOutput
from shared.devices import OperatingState


@dataclass(frozen=True)
class LoopOutput:
    t: float
    command: JointVelocityCommand  # what goes to the driver (supervised)
    stop: Stop | None
    operating_state: OperatingState
    workflow: WorkflowOutput | None = None
    mpc: MPCOutput | None = None
    operator: OperatorOutput | None = None
    replies: tuple[CommandReply, ...] = ()


class _Perception:
    def __init__(self) -> None:
        self.detection: MicroscopeDetection | None = None
        self.bscan: BScanPerception | None = None

    def take(self, detection: MicroscopeDetection | None, bscan: BScanPerception | None) -> None:
        if detection is not None:
            self.detection = detection
        if bscan is not None:
            self.bscan = bscan


class AutonomyLoop:
    def __init__(self, settings: RobotSettings | None = None, kinematics: Kinematics | None = None) -> None:
        self.settings = settings or RobotSettings()
        self.kin = kinematics or Kinematics()
        self.workflow = Workflow(self.settings.workflow, self.kin)
        self.mpc = MPCController(self.settings.mpc, self.kin)
        self.supervisor = Supervisor(self.settings.supervisor, self.kin)
        self._seen = _Perception()
        perception = self.settings.workflow.perception
        self.tip_from_bscan = TipFromBScan(perception.min_confidence, perception.detection_stale_s)

    def _couple(self, cmd: OperatorCommand) -> None:
        """E-stop and reset act on the supervisor as well as on the workflow."""
        if cmd.kind is CommandKind.ESTOP:
            self.supervisor.estop(cmd.received_t, cmd.note or "operator e-stop")
        elif cmd.kind is CommandKind.RESET and self.workflow.state is TaskState.ESTOPPED:
            self.supervisor.reset(cmd.received_t)
            self.mpc.reset()

    def handle(self, cmd: OperatorCommand) -> CommandReply:
        """An operator command, applied now (the shell's goal queries get this reply)."""
        self._couple(cmd)
        return self.workflow.handle(cmd)

    def step(
        self,
        t: float,
        robot: RobotState,
        detection: MicroscopeDetection | None = None,
        bscan: BScanPerception | None = None,
        commands: tuple[OperatorCommand, ...] | list = (),
    ) -> LoopOutput:
        detection = self.tip_from_bscan.fill(t, detection, bscan)
        self._seen.take(detection, bscan)
        for cmd in commands:
            self._couple(cmd)
        wf = self.workflow.step(t, robot, detection, bscan, commands)
        mpc_out = None
        command = None
        planning = wf.target.mode is not MotionMode.HOLD
        if self.supervisor.latched is None:
            if planning:
                mpc_out = self.mpc.step(t, robot.q, wf.target)
                command = mpc_out.command
            else:  # holding: zero velocity (the supervisor's acceleration clamp ramps down)
                command = JointVelocityCommand.zero(t, "hold")
        ctx = SupervisorContext(
            t=t,
            robot=robot,
            p_rcm=wf.p_rcm,
            bscan=self._seen.bscan,
            detection=self._seen.detection,
            requires_microscope=wf.requires_microscope,
            allow_below_ilm=wf.allow_below_ilm,
            subretinal_goal_row=None if wf.bscan_goal_px is None else float(wf.bscan_goal_px[1]),
        )
        safe, stop = self.supervisor.check(command, ctx)
        if mpc_out is not None:
            self.mpc.notify_sent(safe.qdot)
        else:
            self.mpc.idle(safe.qdot)
        if stop is not None:
            self.workflow.notify_stop(stop)
            wf = self.workflow.output(mark_delivered=True)
        return LoopOutput(t, safe, stop, self._operating_state(wf, stop), wf, mpc_out, None, wf.replies)

    def _operating_state(self, wf: WorkflowOutput, stop: Stop | None) -> OperatingState:
        if self.supervisor.latched is not None or wf.state is TaskState.ESTOPPED:
            return OperatingState.FAULT
        if stop is not None or wf.state in (TaskState.PAUSED, TaskState.ABORTED):
            return OperatingState.PAUSED
        return OperatingState.ENABLED


class AssistedLoop:
    """Robot-assisted trials: the simulated operator drives the robot through the supervisor.

    ``p_rcm`` (the sclera point the cooperative controller pivots about) and the operator's goals
    may be given later; until the sclera point is known the robot holds.
    """

    def __init__(
        self,
        operator: HandInput,
        p_rcm: np.ndarray | None = None,
        settings: RobotSettings | None = None,
        kinematics: Kinematics | None = None,
    ) -> None:
        self.settings = settings or RobotSettings()
        self.kin = kinematics or Kinematics()
        self.p_rcm = None if p_rcm is None else np.asarray(p_rcm, float).copy()
        self.operator = operator
        self.controller = CooperativeController(self.settings.assist, self.kin, self.settings.mpc.dt)
        self.supervisor = Supervisor(self.settings.supervisor, self.kin)
        self._seen = _Perception()
        self._goal_row: float | None = None

    def set_microscope_goal(self, px: tuple[float, float]) -> None:
        self.operator.set_microscope_goal(px)

    def set_bscan_goal(self, col_row: tuple[float, float]) -> None:
        self.operator.set_bscan_goal(col_row)
        self._goal_row = float(col_row[1])

    def retract(self) -> None:
        self.operator.retract()

    def estop(self, t: float, reason: str = "operator e-stop") -> Stop:
        return self.supervisor.estop(t, reason)

    def reset(self, t: float) -> bool:
        """Clear a latched e-stop; the operator's hand re-settles on the handle."""
        self.operator.regrip()
        return self.supervisor.reset(t)

    def step(
        self,
        t: float,
        robot: RobotState,
        detection: MicroscopeDetection | None = None,
        bscan: BScanPerception | None = None,
    ) -> LoopOutput:
        self._seen.take(detection, bscan)
        op = self.operator.step(t, robot, detection, bscan)
        if self.p_rcm is None:  # no pivot yet: nothing may move
            cmd = JointVelocityCommand.zero(t, "hold")
        else:
            cmd = self.controller.step(t, robot.q, op.force, self.p_rcm)
        inside = op.phase.value in ("insert", "hold", "retract")
        ctx = SupervisorContext(
            t=t,
            robot=robot,
            p_rcm=self.p_rcm,
            bscan=self._seen.bscan,
            detection=self._seen.detection,
            requires_microscope=False,
            allow_below_ilm=inside,
            subretinal_goal_row=self._goal_row if op.phase.value in ("insert", "hold") else None,
        )
        safe, stop = self.supervisor.check(cmd, ctx)
        state = (
            OperatingState.FAULT
            if self.supervisor.latched is not None
            else (OperatingState.PAUSED if stop is not None else OperatingState.ENABLED)
        )
        return LoopOutput(t, safe, stop, state, None, None, op)
