"""Robot control logic, without I/O: kinematics helpers, Broyden visual servoing, the LTV MPC with
the remote centre of motion, the safety supervisor, the workflow state machine, the
robot-assisted cooperative controller, and the cycle that wires them (``loop``).

Every class is driven by explicit, time-stamped inputs (``t`` from a clock the caller owns) and is
deterministic, so the real-time Zenoh shell and the lockstep simulation run the same objects.
"""

from services.robot.logic.assisted import CooperativeController, HandInput
from services.robot.logic.kinematics import Kinematics, ToolPose
from services.robot.logic.loop import AssistedLoop, AutonomyLoop, LoopOutput
from services.robot.logic.mpc import MPCController, MPCOutput
from services.robot.logic.servo import BroydenJacobian, VisualServo2D
from services.robot.logic.settings import (
    AssistSettings,
    InsertionSettings,
    MPCSettings,
    NavigationSettings,
    PerceptionSettings,
    RobotSettings,
    ServoSettings,
    SupervisorSettings,
    WorkflowSettings,
)
from services.robot.logic.supervisor import Supervisor, SupervisorContext
from services.robot.logic.types import (
    BScanGeometry,
    BScanPerception,
    CommandKind,
    CommandReply,
    Event,
    HalfSpace,
    JointVelocityCommand,
    MicroscopeDetection,
    MotionMode,
    MotionTarget,
    OperatorCommand,
    RobotState,
    Stop,
    StopCode,
)
from services.robot.logic.workflow import NavPhase, TaskState, Workflow, WorkflowOutput

__all__ = [
    "AssistSettings",
    "AssistedLoop",
    "AutonomyLoop",
    "BScanGeometry",
    "BScanPerception",
    "BroydenJacobian",
    "CommandKind",
    "CommandReply",
    "CooperativeController",
    "Event",
    "HalfSpace",
    "InsertionSettings",
    "JointVelocityCommand",
    "Kinematics",
    "LoopOutput",
    "MPCController",
    "MPCOutput",
    "MPCSettings",
    "MicroscopeDetection",
    "MotionMode",
    "MotionTarget",
    "NavPhase",
    "NavigationSettings",
    "OperatorCommand",
    "HandInput",
    "PerceptionSettings",
    "RobotSettings",
    "RobotState",
    "ServoSettings",
    "Stop",
    "StopCode",
    "Supervisor",
    "SupervisorContext",
    "SupervisorSettings",
    "TaskState",
    "ToolPose",
    "VisualServo2D",
    "Workflow",
    "WorkflowOutput",
    "WorkflowSettings",
]
