"""The robot logic's inputs and outputs as plain dataclasses.

The service shell converts bus messages (``shared.messages``) into these and back; the lockstep
simulation builds them directly.  Every input carries the time it was *received* on the control
clock (``received_t``), which is what staleness is judged on: a sender's clock never decides
whether its data is fresh.  ``latency_s`` (capture to receipt, as estimated by the shell from
header stamps) is used only to pair a measurement with the robot pose at capture time and can
only make data look older, never fresher.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from shared.layers import LAYER_MIN_SUPPORT, LAYER_REACH_COLS, layer_row_at

# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RobotState:
    """Measured joint state (CRTK ``measured_js``) at time ``t`` on the control clock."""

    t: float
    q: np.ndarray  # (5,) [m, m, m, rad, rad]
    qd: np.ndarray | None = None  # (5,) measured joint velocity, if the driver gives one


@dataclass(frozen=True)
class MicroscopeDetection:
    """Needle tip and base in the microscope image, from the microscope network."""

    received_t: float
    tip_px: tuple[float, float] | None  # (u, v); None when the needle is not visible
    base_px: tuple[float, float] | None
    confidence: float
    latency_s: float = 0.0  # capture -> receipt estimate (>= 0 used)
    image_size: tuple[int, int] = (640, 480)  # (width, height)
    magnification: float = 0.0  # the microscope's zoom at capture as the camera reported it (0: unknown)
    # The tip was not seen, only placed from the base and the needle's axis (``m.ToolDetection.tip_estimated``):
    # the servo steers on it but neither learns from it nor takes it as the needle found or aligned.
    estimated: bool = False
    base_confidence: float = 0.0  # 0 unless the base lies in the image with a sane confidence
    zoom_centre_px: tuple[float, float] | None = None  # what the zoom scales about, as measured (None: not yet)
    # The microscope did not see the tip and a B-scan did: the tip stands where the B-scan's tip column lies
    # in the image (``tip_from_bscan``); ``estimated`` as well, but good enough to count as aligned.
    from_bscan: bool = False

    @property
    def capture_t(self) -> float:
        return self.received_t - max(0.0, self.latency_s)


@dataclass(frozen=True)
class BScanGeometry:
    aline_spacing_m: float  # lateral distance between A-lines (columns)
    depth_spacing_m: float  # depth per row
    n_alines: int
    n_depth: int = 1024
    # Where the scan line lay in the microscope image (``m.ScanGeometry``): column c at x0 + t dx with
    # t = -1 + (2c + 1) / n_alines; None when the B-scan's sender did not say.
    x0_px: tuple[float, float] | None = None
    dx_px: tuple[float, float] | None = None

    def column_to_image_px(self, col: float) -> np.ndarray | None:
        if self.x0_px is None or self.dx_px is None:
            return None
        t = -1.0 + (2.0 * col + 1.0) / self.n_alines
        return np.asarray(self.x0_px, float) + t * np.asarray(self.dx_px, float)


@dataclass(frozen=True)
class BScanPerception:
    """Tool key points and retinal layers in one B-scan; ``(col, row)`` pixel coordinates."""

    received_t: float
    tip_px: tuple[float, float] | None  # (col, row); None when the needle is not visible
    base_px: tuple[float, float] | None
    confidence: float
    ilm_row: np.ndarray  # (n_alines,) float, ILM row per A-line
    rpe_row: np.ndarray  # (n_alines,) float, RPE row per A-line
    layer_valid: np.ndarray  # (n_alines,) bool
    geometry: BScanGeometry
    latency_s: float = 0.0

    @property
    def capture_t(self) -> float:
        return self.received_t - max(0.0, self.latency_s)

    # Under the needle the B-scan is shadowed: rows at unsegmented columns are fitted from nearby ones
    # (shared.layers).
    LAYER_REACH_COLS: ClassVar[int] = LAYER_REACH_COLS
    LAYER_MIN_SUPPORT: ClassVar[int] = LAYER_MIN_SUPPORT

    def _layer_at(self, rows: np.ndarray, col: float) -> float | None:
        return layer_row_at(rows, self.layer_valid, col, self.LAYER_REACH_COLS, self.LAYER_MIN_SUPPORT)

    def ilm_at(self, col: float) -> float | None:
        """ILM row at column ``col``: segmented there, or fitted from segmented columns nearby."""
        return self._layer_at(self.ilm_row, col)

    def rpe_at(self, col: float) -> float | None:
        return self._layer_at(self.rpe_row, col)

    def tip_to_ilm_m(self) -> float | None:
        """Depth from the tip down to the ILM below it (positive while the tip is above)."""
        if self.tip_px is None:
            return None
        ilm = self.ilm_at(self.tip_px[0])
        return None if ilm is None else (ilm - self.tip_px[1]) * self.geometry.depth_spacing_m

    def tip_to_rpe_m(self) -> float | None:
        if self.tip_px is None:
            return None
        rpe = self.rpe_at(self.tip_px[0])
        return None if rpe is None else (rpe - self.tip_px[1]) * self.geometry.depth_spacing_m

    def tip_image_px(self) -> np.ndarray | None:
        """Where the tip the B-scan shows lies in the microscope image (the scan line at its column)."""
        return None if self.tip_px is None else self.geometry.column_to_image_px(self.tip_px[0])

    def to_metric(self, col_row: tuple[float, float] | np.ndarray) -> np.ndarray:
        """(col, row) px -> (lateral, depth) m in the B-scan plane (anisotropic spacing)."""
        g = self.geometry
        return np.array([col_row[0] * g.aline_spacing_m, col_row[1] * g.depth_spacing_m])


class CommandKind(str, enum.Enum):
    MICROSCOPE_GOAL = "microscope_goal"  # px = (u, v)
    BSCAN_GOAL = "bscan_goal"  # px = (col, row)
    CONFIRM_ENTRY = "confirm_entry"  # the needle has entered the eye: record the sclera point
    START = "start"
    PAUSE = "pause"
    RESUME = "resume"
    ABORT = "abort"
    RETRACT = "retract"
    ESTOP = "estop"
    RESET = "reset"
    NEW_TRIAL = "new_trial"


@dataclass(frozen=True)
class OperatorCommand:
    kind: CommandKind
    received_t: float
    px: tuple[float, float] | None = None  # goal pixel for the two goal kinds
    # confirm_entry: the sclera entry point lies this far behind the tip, on the shaft (None: the
    # workflow's ``entry_offset_m`` setting)
    shaft_offset_m: float | None = None
    note: str = ""


@dataclass(frozen=True)
class CommandReply:
    accepted: bool
    message: str


# --------------------------------------------------------------------------------------------
# Motion targets (workflow -> MPC) and commands (MPC -> supervisor -> driver)
# --------------------------------------------------------------------------------------------


class MotionMode(str, enum.Enum):
    HOLD = "hold"
    MOVE = "move_cp"  # go to a Cartesian tip waypoint
    INSERT = "insert"  # along the insertion line, tip kept on it
    RETRACT = "retract"  # back along the insertion line, tip kept on it


@dataclass(frozen=True)
class HalfSpace:
    """Allowed region ``normal . p <= offset`` (m); the depth limit the tip may not cross."""

    normal: np.ndarray
    offset: float

    def violation(self, p: np.ndarray) -> float:
        return float(np.dot(self.normal, p) - self.offset)


@dataclass(frozen=True)
class MotionTarget:
    """What the MPC should do this cycle (the workflow's CRTK-style setpoint)."""

    mode: MotionMode
    position: np.ndarray  # (3,) goal tip position (m); for INSERT/RETRACT the line's end point
    rcm: np.ndarray | None = None  # sclera entry point, once recorded
    line_origin: np.ndarray | None = None  # INSERT/RETRACT: a point of the insertion line
    line_direction: np.ndarray | None = None  # INSERT/RETRACT: unit direction of the line
    depth_limit: HalfSpace | None = None
    direction: np.ndarray | None = None  # needle direction to keep when there is no RCM

    @staticmethod
    def hold(
        p: np.ndarray,
        rcm: np.ndarray | None = None,
        direction: np.ndarray | None = None,
        depth_limit: HalfSpace | None = None,
    ) -> MotionTarget:
        return MotionTarget(
            MotionMode.HOLD, np.asarray(p, float).copy(), rcm, direction=direction, depth_limit=depth_limit
        )

    @staticmethod
    def along_line(
        mode: MotionMode,
        origin: np.ndarray,
        direction: np.ndarray,
        distance_m: float,
        rcm: np.ndarray | None,
        depth_limit: HalfSpace | None = None,
    ) -> MotionTarget:
        o = np.asarray(origin, float).copy()
        u = np.asarray(direction, float) / float(np.linalg.norm(direction))
        return MotionTarget(mode, o + distance_m * u, rcm, o, u, depth_limit)

    @property
    def on_line(self) -> bool:
        return self.mode in (MotionMode.INSERT, MotionMode.RETRACT) and self.line_direction is not None


@dataclass(frozen=True)
class JointVelocityCommand:
    """A ``servo_jv`` setpoint: joint velocities to hold until the next command."""

    t: float  # control-clock time the command was computed for
    qdot: np.ndarray  # (5,)
    source: str = "mpc"  # "mpc", "fallback", "stop", "assist", "supervisor"
    fallback_steps: int = 0  # cycles since the last successful solve (0: fresh solution)
    twist: np.ndarray | None = None  # (6,) [v; w] spatial tip twist the joint velocities realise
    clamped: tuple[str, ...] = ()  # supervisor clamps applied

    @staticmethod
    def zero(t: float, source: str = "stop") -> JointVelocityCommand:
        return JointVelocityCommand(t, np.zeros(5), source)


class StopCode(str, enum.Enum):
    ESTOP = "ESTOP"
    NO_COMMAND = "NO_COMMAND"
    COMMAND_TIMEOUT = "COMMAND_TIMEOUT"
    INVALID_COMMAND = "INVALID_COMMAND"
    SOLVER_FAILED = "SOLVER_FAILED"
    ROBOT_STATE_STALE = "ROBOT_STATE_STALE"
    JOINT_LIMIT = "JOINT_LIMIT"
    RCM_ERROR = "RCM_ERROR"
    DEPTH_RPE = "DEPTH_RPE"
    DEPTH_GOAL = "DEPTH_GOAL"
    DEPTH_ILM = "DEPTH_ILM"
    STALE_BSCAN = "STALE_BSCAN"
    STALE_DETECTION = "STALE_DETECTION"


@dataclass(frozen=True)
class Stop:
    """Why the supervisor stopped motion this cycle: a machine-readable code and a message."""

    code: StopCode
    message: str
    t: float
    latched: bool = False


@dataclass(frozen=True)
class Event:
    t: float
    kind: str  # "state", "rejected", "accepted", "paused", "jacobian", "info", "volume_request"
    message: str
    data: dict[str, Any] = field(default_factory=dict)
