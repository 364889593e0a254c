"""The key-expression scheme and the table of every topic: one place, imported by everyone.

Keys are ``<prefix>/<rig>/<service>/<topic>``.  ``service`` names the component that publishes
(the camera is its own component so it can live on the OCT host or the GPU host by deployment).
Each topic names its message type and its QoS kind; the QoS kinds are defined in ``shared.bus``.
Keys under ``<prefix>/<rig>/sim/`` carry simulation ground truth: only simulated drivers and
evaluation subscribe to them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from shared import messages as m

DEFAULT_PREFIX = "eyesurg"
DEFAULT_RIG = "rig0"
_CHUNK = re.compile(r"^[A-Za-z0-9_\-]+$")

SERVICES = ("robot", "oct", "camera", "inference", "gateway")
COMPONENTS = SERVICES + ("sim", "trials")


def check_chunk(name: str, what: str) -> str:
    if not _CHUNK.match(name or ""):
        raise ValueError(f"{what} {name!r} must be letters, digits, '_' or '-' (one key chunk)")
    return name


@dataclass(frozen=True)
class Topic:
    component: str
    name: str
    msg: type[m.Message]
    qos: str

    def key(self, prefix: str = DEFAULT_PREFIX, rig: str = DEFAULT_RIG) -> str:
        return f"{check_chunk(prefix, 'prefix')}/{check_chunk(rig, 'rig')}/{self.component}/{self.name}"

    @property
    def id(self) -> str:
        return f"{self.component}/{self.name}"


def liveliness_key(service: str, prefix: str = DEFAULT_PREFIX, rig: str = DEFAULT_RIG) -> str:
    return f"{prefix}/{rig}/{check_chunk(service, 'service')}/alive"


def liveliness_pattern(prefix: str = DEFAULT_PREFIX, rig: str = DEFAULT_RIG) -> str:
    return f"{prefix}/{rig}/*/alive"


def status_key(service: str, prefix: str = DEFAULT_PREFIX, rig: str = DEFAULT_RIG) -> str:
    return f"{prefix}/{rig}/{check_chunk(service, 'service')}/status"


def status_pattern(prefix: str = DEFAULT_PREFIX, rig: str = DEFAULT_RIG) -> str:
    return f"{prefix}/{rig}/*/status"


CAMERA_FRAME = Topic("camera", "frame", m.CameraFrame, "frame")
CAMERA_PREVIEW = Topic("camera", "preview", m.JpegImage, "frame")
BSCAN = Topic("oct", "bscan", m.BScan, "bscan")
BSCAN_PREVIEW = Topic("oct", "preview", m.JpegImage, "frame")
CSCAN = Topic("oct", "volume", m.CScan, "bscan")
CALIBRATION = Topic("oct", "calibration", m.Calibration, "state")
VOLUME_REQUEST = Topic("robot", "volume_request", m.VolumeRequest, "command")
TOOL_DETECTION = Topic("inference", "tool", m.ToolDetection, "detection")
BSCAN_PERCEPTION = Topic("inference", "bscan", m.BScanPerception, "detection")
ROBOT_STATE = Topic("robot", "state", m.RobotState, "state")
ROBOT_COMMAND = Topic("robot", "command", m.RobotCommand, "state")
TASK_STATE = Topic("robot", "task", m.TaskState, "state")
SUPERVISOR_STOP = Topic("robot", "stop", m.SupervisorStop, "command")
TRIAL_RECORD = Topic("trials", "record", m.TrialRecord, "command")
GOAL = Topic("gateway", "goal", m.Goal, "command")  # queried: the robot replies GoalReply
OPERATOR = Topic("gateway", "operator", m.OperatorCommand, "command")
ESTOP = Topic("gateway", "estop", m.EStop, "command")
SIM_TRUTH = Topic("sim", "truth", m.SimTruth, "detection")

ALL_TOPICS: tuple[Topic, ...] = (
    CAMERA_FRAME,
    CAMERA_PREVIEW,
    BSCAN,
    BSCAN_PREVIEW,
    CSCAN,
    CALIBRATION,
    VOLUME_REQUEST,
    TOOL_DETECTION,
    BSCAN_PERCEPTION,
    ROBOT_STATE,
    ROBOT_COMMAND,
    TASK_STATE,
    SUPERVISOR_STOP,
    TRIAL_RECORD,
    GOAL,
    OPERATOR,
    ESTOP,
    SIM_TRUTH,
)
BY_ID: dict[str, Topic] = {t.id: t for t in ALL_TOPICS}


def topic_for_key(key: str) -> Topic | None:
    parts = str(key).split("/")
    if len(parts) != 4:
        return None
    return BY_ID.get(f"{parts[2]}/{parts[3]}")
