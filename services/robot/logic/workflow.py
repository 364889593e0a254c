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

Plain class, deterministic: inputs are explicit and time-stamped (``t`` from the caller's
clock), outputs are the MPC's motion target, the state, what it waits for and events.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from services.robot.logic.kinematics import Kinematics
from services.robot.logic.servo import VisualServo2D
from services.robot.logic.settings import WorkflowSettings
from services.robot.logic.supervisor import PoseHistory, data_age
from services.robot.logic.types import (
    BScanPerception,
    CommandKind,
    CommandReply,
    Event,
    HalfSpace,
    MicroscopeDetection,
    MotionMode,
    MotionTarget,
    OperatorCommand,
    RobotState,
    Stop,
    StopCode,
)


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


MOTION_STATES = (TaskState.NAVIGATE, TaskState.INSERT, TaskState.RETRACT)
_Z = np.array([0.0, 0.0, 1.0])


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
    jacobian_px_per_m: np.ndarray | None = None
    replies: tuple[CommandReply, ...] = ()  # one per command handled in this step, in order


class Workflow:
    def __init__(self, settings: WorkflowSettings | None = None, kinematics: Kinematics | None = None) -> None:
        self.s = settings or WorkflowSettings()
        self.kin = kinematics or Kinematics()
        self.servo = VisualServo2D(self.s.servo)
        self.history = PoseHistory(self.s.history_s)
        self.state = TaskState.WAIT_ENTRY
        self.phase: NavPhase | None = None
        self.p_rcm: np.ndarray | None = None
        self.message = "waiting for the needle to enter the eye"
        # Events since the last delivered output; anything emitted after an output (a command
        # handled between cycles) is delivered with the next step's output.
        self._events: list[Event] = []
        self._delivered = 0
        self._replies: list[CommandReply] = []
        self._t = 0.0
        self._t_last: float | None = None
        self._robot: RobotState | None = None
        self._p: np.ndarray | None = None
        self._d: np.ndarray | None = None
        # The newest *trusted* perception (tip found, confidence >= min_confidence) drives the workflow;
        # the newest of any kind only explains a pause.  An untrusted frame is no new information: the
        # workflow pauses only once nothing trusted arrived within the staleness limit, so one
        # low-confidence frame among good ones does not stop a procedure.
        self._det: MicroscopeDetection | None = None
        self._bscan: BScanPerception | None = None
        self._det_latest: MicroscopeDetection | None = None
        self._bscan_latest: BScanPerception | None = None
        self._hold_p: np.ndarray | None = None
        self._hold_d: np.ndarray | None = None
        self._paused_from: TaskState | None = None
        self._pause_reason = ""
        self._waiting: str | None = None  # holding still for a late perception (not a pause)
        self._rpe_hold_since: float | None = None  # inserting: holding since then for the retina to move back
        self._moving_since = -math.inf  # when navigation last started or resumed
        self.waits = 0  # how often this trial held for a late perception
        self.durations_s: dict[str, float] = {}
        self._new_trial()

    def _new_trial(self) -> None:
        self.goal_px: np.ndarray | None = None
        self.bscan_goal: np.ndarray | None = None
        self.insertion_distance_m: float | None = None
        self._wp: np.ndarray | None = None
        self._arrived_t: float | None = None
        self._err_px: float | None = None
        self._realigning = False  # aligning again after the error passed realign_px while lowering
        self._line_o: np.ndarray | None = None
        self._line_u: np.ndarray | None = None
        self._retract_o: np.ndarray | None = None
        self._retract_u: np.ndarray | None = None
        self._retract_dist = 0.0
        self._inserted = False
        self.durations_s = {}
        self._waiting = None
        self.waits = 0

    # ---- helpers -----------------------------------------------------------------------------

    def _event(self, kind: str, message: str, **data) -> None:
        self._events.append(Event(self._t, kind, message, data))

    def _go(self, state: TaskState, message: str) -> None:
        prev = self.state
        self.state = state
        self.message = message
        self._waiting = None
        self._rpe_hold_since = None
        if state not in MOTION_STATES and self._p is not None:
            self._hold_p, self._hold_d = self._p.copy(), self._d.copy()
        self._event("state", message, previous=prev.value, state=state.value)

    def _reject(self, message: str) -> CommandReply:
        self._event("rejected", message)
        return CommandReply(False, message)

    def _accept(self, message: str) -> CommandReply:
        self._event("accepted", message)
        return CommandReply(True, message)

    def _untrusted(self, p: MicroscopeDetection | BScanPerception, view: str) -> str | None:
        """Why a perception is not trusted, or None."""
        if p.tip_px is None:
            return f"needle not detected in the {view}"
        if p.confidence < self.s.perception.min_confidence:
            kind = "microscope detection" if view == "microscope view" else "B-scan detection"
            return f"{kind} confidence {p.confidence:.2f} < {self.s.perception.min_confidence:.2f}"
        return None

    def _perception_problem(self, trusted: MicroscopeDetection | BScanPerception | None,
                            latest: MicroscopeDetection | BScanPerception | None, view: str, what: str,
                            stale_s: float, untrusted_span_s: float | None = None) -> str | None:
        """``stale_s`` bounds the trusted perception's age (since capture); ``untrusted_span_s``, when given,
        also bounds the capture-time span of newer, untrusted ones (a run of missed frames)."""
        if latest is None:
            return f"no {what} received"
        if trusted is None:
            return self._untrusted(latest, view)
        age = data_age(self._t, trusted.received_t, trusted.latency_s)
        if age > stale_s:
            if trusted is latest:
                return f"{what} is {age * 1e3:.0f} ms old"
            return f"{self._untrusted(latest, view)} (nothing trusted for {age * 1e3:.0f} ms)"
        if untrusted_span_s is not None and latest is not trusted:
            span = latest.capture_t - trusted.capture_t
            if span > untrusted_span_s:
                return f"{self._untrusted(latest, view)} (nothing trusted in {span * 1e3:.0f} ms of B-scans)"
        return None

    def _detection_problem(self, strict: bool = False) -> str | None:
        """``strict`` (starting or resuming): the newest detection itself must be trusted."""
        ps = self.s.perception
        problem = self._perception_problem(self._det, self._det_latest, "microscope view", "microscope detection",
                                           ps.detection_stale_s)
        if problem is None and strict and self._det_latest is not None:
            problem = self._untrusted(self._det_latest, "microscope view")
        return problem

    def _carried_forward(self, b: BScanPerception | None, to_layer_m: float | None) -> float | None:
        """A tip-to-layer depth from B-scan ``b``, less how far the tip has moved down since its capture."""
        if b is None or to_layer_m is None or self._p is None or not self.history.covers(b.capture_t):
            return None
        return to_layer_m - float(self.history.at(b.capture_t)[2] - self._p[2])

    def _far_from_tissue(self, b: BScanPerception | None) -> bool:
        """The trusted B-scan ``b``'s ILM clearance, carried forward by the motion since, is still large."""
        clearance = self._carried_forward(b, b.tip_to_ilm_m() if b is not None else None)
        return clearance is not None and clearance >= self.s.perception.far_clearance_m

    def _bscan_problem(self, need_ilm: bool = True, strict: bool = False, inserting: bool = False) -> str | None:
        """``strict`` (starting or resuming an insertion or a descent): the newest B-scan itself must be
        trusted.  ``inserting``: the trusted B-scan may be ``bscan_stale_s`` old, but B-scans that missed
        the needle may span at most ``insert_stale_s`` after it.  Otherwise, far from the retina, a trusted
        B-scan stays good for ``bscan_far_stale_s``."""
        ps = self.s.perception
        stale_s, span_s = ps.bscan_stale_s, (ps.insert_stale_s if inserting else None)
        if not inserting and not strict and self._far_from_tissue(self._bscan):
            stale_s = max(stale_s, ps.bscan_far_stale_s)
        problem = self._perception_problem(self._bscan, self._bscan_latest, "B-scan", "B-scan perception", stale_s,
                                           span_s)
        if problem is None and strict and self._bscan_latest is not None:
            problem = self._untrusted(self._bscan_latest, "B-scan")
        if problem is None and need_ilm and self._bscan is not None and self._bscan.tip_to_ilm_m() is None:
            return "no ILM segmentation below the needle tip"
        return problem

    def _hold_reason(self, trusted: MicroscopeDetection | BScanPerception | None, what: str, start_s: float,
                     end_s: float) -> str | None:
        """Hold still while the trusted perception's age lies in (``start_s``, ``end_s``]."""
        if trusted is None:
            return None
        age = data_age(self._t, trusted.received_t, trusted.latency_s)
        if start_s < age <= end_s:
            return f"holding for a fresh {what} (the last is {age * 1e3:.0f} ms old)"
        return None

    def _detection_hold(self) -> str | None:
        """Why to hold still for a microscope detection: the newest one is trusted (nothing newer came at all,
        so the pipeline is slow rather than the needle lost) and between ``hold_late_s`` and ``late_pause_s`` old."""
        if self._det_latest is not self._det:
            return None
        ps = self.s.perception
        return self._hold_reason(self._det, "microscope detection", ps.hold_late_s, ps.late_pause_s)

    def _bscan_hold(self, inserting: bool = False) -> str | None:
        """Why to hold still for a B-scan: before the supervisor's staleness limit would stop a deeper step.

        The trusted B-scan is older than ``hold_late_s`` (``far_hold_s`` far from tissue) but not yet
        ``late_pause_s`` old, when the workflow pauses.  That holds whether nothing newer came at all (a
        slow pipeline) or newer B-scans lost the needle: standing still is as safe as a pause and lets the
        plane catch up with the needle.  While inserting, B-scans that lost the needle pause sooner
        (``insert_stale_s`` of them, or a trusted one ``bscan_stale_s`` old)."""
        b = self._bscan
        ps = self.s.perception
        far = not inserting and b is not None and self._far_from_tissue(b)
        end = max(ps.late_pause_s, ps.bscan_far_stale_s) if far else ps.late_pause_s
        what = "B-scan perception"
        if self._bscan_latest is not b:
            what = "B-scan that shows the needle"
            if inserting:
                end = ps.bscan_stale_s
        if not inserting and self._t - self._moving_since <= ps.late_pause_s:
            end = math.inf  # just started or resumed on an older B-scan: the plane gets late_pause_s to show it
        return self._hold_reason(b, what, ps.far_hold_s if far else ps.hold_late_s, end)

    def _rpe_hold(self) -> str | None:
        """Why to hold the insertion for the retina to move back: the tip is within ``rpe_hold_m`` of the
        RPE in the latest trusted B-scan (fresh, and carried forward by the motion since), short of the end."""
        ins = self.s.insertion
        b = self._bscan
        to_rpe_now = self._carried_forward(b, b.tip_to_rpe_m() if b is not None else None)
        if to_rpe_now is None or self._bscan_problem(need_ilm=False, inserting=True) is not None \
                or self._settled_at(self._line_o + self.insertion_distance_m * self._line_u):
            self._rpe_hold_since = None
            return None
        band = ins.rpe_hold_m + (ins.rpe_hold_hysteresis_m if self._rpe_hold_since is not None else 0.0)
        if to_rpe_now >= band:
            self._rpe_hold_since = None
            return None
        if self._rpe_hold_since is None:
            self._rpe_hold_since = self._t
        return f"holding: the tip is {to_rpe_now * 1e6:.0f} µm above the RPE (the retina came up)"

    def _hold_for_late(self, reason: str | None) -> bool:
        """Hold (or stop holding) for a late perception; True while holding."""
        if reason is None:
            if self._waiting is not None:
                self._waiting = None
                self.message = "fresh perception; moving on"
                self._event("info", self.message)
            return False
        if self._waiting is None:
            self.waits += 1
            self._hold_p, self._hold_d = self._p.copy(), self._d.copy()
            self._event("wait", reason)
        self._waiting = reason
        self.message = reason
        return True

    def _speed(self) -> float:
        return self.history.speed()

    def _settled_at(self, wp: np.ndarray) -> bool:
        nav = self.s.navigation
        return bool(np.linalg.norm(self._p - wp) <= nav.reach_tol_m and self._speed() <= nav.settle_speed_m_s)

    # ---- operator commands -------------------------------------------------------------------

    def handle(self, cmd: OperatorCommand) -> CommandReply:
        """Apply one operator command now; invalid ones are rejected and change nothing."""
        self._t = max(self._t, cmd.received_t)
        k, st = cmd.kind, self.state
        if k is CommandKind.ESTOP:
            if st is not TaskState.ESTOPPED:
                self._paused_from = None
                self._go(TaskState.ESTOPPED, f"e-stop engaged{': ' + cmd.note if cmd.note else ''}")
            return self._accept("e-stop engaged")
        if k is CommandKind.RESET:
            if st is not TaskState.ESTOPPED:
                return self._reject("reset only clears an engaged e-stop")
            if self.p_rcm is None:
                self._go(TaskState.WAIT_ENTRY, "e-stop reset; waiting for the needle to enter the eye")
            else:
                self._go(TaskState.ABORTED, "e-stop reset; robot holding. Retract or start a new trial")
            return self._accept("e-stop reset")
        if st is TaskState.ESTOPPED:
            return self._reject(f"e-stop engaged: '{k.value}' refused until reset")
        if self._robot is None:
            return self._reject("no robot state received yet")

        if k is CommandKind.CONFIRM_ENTRY:
            if st is not TaskState.WAIT_ENTRY:
                return self._reject("the sclera entry point is already recorded")
            off = float(self.s.entry_offset_m if cmd.shaft_offset_m is None else cmd.shaft_offset_m)
            if not (0.0 <= off < 0.05):
                return self._reject(f"shaft offset {off} m out of range [0, 0.05)")
            self.p_rcm = self._p - off * self._d
            self._go(TaskState.WAIT_MICROSCOPE_GOAL, "sclera entry recorded; click the goal in the microscope view")
            return self._accept("sclera entry point recorded")
        if k is CommandKind.MICROSCOPE_GOAL:
            return self._microscope_goal(cmd)
        if k is CommandKind.BSCAN_GOAL:
            return self._bscan_goal(cmd)
        if k is CommandKind.START:
            return self._start()
        if k is CommandKind.PAUSE:
            if st not in MOTION_STATES:
                return self._reject(f"nothing to pause in state '{st.value}'")
            self._pause(f"paused by the operator{': ' + cmd.note if cmd.note else ''}")
            return self._accept("paused")
        if k is CommandKind.RESUME:
            return self._resume()
        if k is CommandKind.ABORT:
            if st in (TaskState.ABORTED, TaskState.WAIT_ENTRY):
                return self._reject(f"nothing to abort in state '{st.value}'")
            self._paused_from = None
            self._go(TaskState.ABORTED, "aborted by the operator; robot holding. Retract or start a new trial")
            return self._accept("aborted")
        if k is CommandKind.RETRACT:
            return self._retract()
        if k is CommandKind.NEW_TRIAL:
            if st not in (TaskState.DONE, TaskState.ABORTED):
                return self._reject(f"a new trial starts from 'done' or 'aborted', not '{st.value}'")
            if self._inserted:
                return self._reject("the needle is still inserted: retract first")
            self._new_trial()
            self._go(TaskState.WAIT_MICROSCOPE_GOAL, "new trial; click the goal in the microscope view")
            return self._accept("new trial")
        return self._reject(f"unknown command {k!r}")  # pragma: no cover

    def _microscope_goal(self, cmd: OperatorCommand) -> CommandReply:
        st = self.state
        if self.p_rcm is None:
            return self._reject("confirm the sclera entry first")
        if st not in (TaskState.WAIT_MICROSCOPE_GOAL, TaskState.NAVIGATE):
            return self._reject(f"a microscope goal is not accepted in state '{st.value}'")
        if cmd.px is None or len(cmd.px) != 2 or not np.all(np.isfinite(cmd.px)):
            return self._reject("microscope goal needs a finite (u, v) pixel")
        w, h = self._det.image_size if self._det is not None else self.s.microscope_size_px
        u, v = float(cmd.px[0]), float(cmd.px[1])
        if not (0.0 <= u < w and 0.0 <= v < h):
            return self._reject(f"microscope goal ({u:.1f}, {v:.1f}) px is outside the {w}x{h} image")
        self.goal_px = np.array([u, v])
        self.servo.set_goal(self.goal_px)
        self._event("goal", f"microscope goal ({u:.1f}, {v:.1f}) px", view="microscope", px=[u, v])
        if st is TaskState.NAVIGATE:
            self.phase = NavPhase.ALIGN
            self._realigning = False
            return self._accept("microscope goal replaced; realigning")
        if self.s.auto_start:
            return self._start()
        self.message = "microscope goal set; press start to navigate"
        return self._accept("microscope goal accepted")

    def _bscan_goal(self, cmd: OperatorCommand) -> CommandReply:
        if self.state is not TaskState.WAIT_BSCAN_GOAL:
            return self._reject(f"a B-scan goal is not accepted in state '{self.state.value}'")
        if cmd.px is None or len(cmd.px) != 2 or not np.all(np.isfinite(cmd.px)):
            return self._reject("B-scan goal needs a finite (column, row) pixel")
        problem = self._bscan_problem(need_ilm=False)
        if problem is not None:
            return self._reject(f"cannot place a B-scan goal: {problem}")
        b = self._bscan
        g = b.geometry
        col, row = float(cmd.px[0]), float(cmd.px[1])
        if not (0.0 <= col < g.n_alines and 0.0 <= row < g.n_depth):
            return self._reject(f"B-scan goal ({col:.1f}, {row:.1f}) is outside the {g.n_alines}x{g.n_depth} B-scan")
        ilm, rpe = b.ilm_at(col), b.rpe_at(col)
        if ilm is None or rpe is None:
            return self._reject(f"no ILM/RPE segmentation at column {col:.0f}")
        if row <= ilm:
            return self._reject(f"B-scan goal is above the ILM (row {row:.1f} <= ILM row {ilm:.1f})")
        if row >= rpe:
            return self._reject(f"B-scan goal is below the RPE (row {row:.1f} >= RPE row {rpe:.1f})")
        above_rpe = (rpe - row) * g.depth_spacing_m
        if above_rpe < self.s.insertion.goal_min_above_rpe_m:
            return self._reject(f"B-scan goal is too close to the RPE ({above_rpe * 1e6:.0f} µm above it; "
                                f"the depth guard needs at least {self.s.insertion.goal_min_above_rpe_m * 1e6:.0f} µm)")
        if b.base_px is None:
            return self._reject("the needle's base is not detected in the B-scan, so its axis is unknown")
        tip, base, goal = b.to_metric(b.tip_px), b.to_metric(b.base_px), b.to_metric((col, row))
        axis = tip - base
        if np.linalg.norm(axis) < 1e-9:
            return self._reject("needle tip and base coincide in the B-scan; axis unknown")
        axis /= np.linalg.norm(axis)
        rel = goal - tip
        along = float(rel @ axis)
        off = float(abs(rel[0] * axis[1] - rel[1] * axis[0]))
        if along <= 0.0:
            return self._reject("B-scan goal is behind the needle tip (insertion only moves forward)")
        tol = self.s.insertion.goal_axis_tol_m
        if off > tol:
            return self._reject(f"B-scan goal is {off * 1e6:.0f} µm off the needle axis (tolerance {tol * 1e6:.0f} µm)")
        self.bscan_goal = np.array([col, row])
        self.insertion_distance_m = float(np.linalg.norm(rel))
        self._event("goal", f"B-scan goal ({col:.1f}, {row:.1f}); insertion {self.insertion_distance_m * 1e6:.0f} µm",
                    view="bscan", px=[col, row], distance_m=self.insertion_distance_m)
        if self.s.auto_start:
            return self._start()
        self.message = f"subretinal goal set ({self.insertion_distance_m * 1e6:.0f} µm); press start to insert"
        return self._accept("B-scan goal accepted")

    def _start(self) -> CommandReply:
        st = self.state
        if st is TaskState.WAIT_MICROSCOPE_GOAL:
            if self.goal_px is None:
                return self._reject("click the goal in the microscope view first")
            problem = self._detection_problem(strict=True)
            if problem is not None:
                return self._reject(f"cannot start navigation: {problem}")
            self.phase = NavPhase.ALIGN
            self._realigning = False
            self._wp = self._p.copy()
            self._arrived_t = None
            self._moving_since = self._t
            self._go(TaskState.NAVIGATE, "navigating: aligning with the microscope goal")
            return self._accept("navigation started")
        if st is TaskState.WAIT_BSCAN_GOAL:
            if self.bscan_goal is None or self.insertion_distance_m is None:
                return self._reject("click the subretinal goal in the B-scan first")
            problem = self._bscan_problem(need_ilm=False, strict=True)
            if problem is not None:
                return self._reject(f"cannot start insertion: {problem}")
            self._line_o, self._line_u = self._p.copy(), self._d.copy()
            self._inserted = True
            self._go(TaskState.INSERT, f"inserting {self.insertion_distance_m * 1e6:.0f} µm along the needle axis")
            return self._accept("insertion started")
        return self._reject(f"nothing to start in state '{st.value}'")

    def _pause(self, reason: str) -> None:
        self._paused_from = self.state
        self._pause_reason = reason
        self._go(TaskState.PAUSED, reason)
        self._event("paused", reason, resume_to=self._paused_from.value)

    def _resume(self) -> CommandReply:
        if self.state is not TaskState.PAUSED or self._paused_from is None:
            return self._reject(f"nothing to resume in state '{self.state.value}'")
        to = self._paused_from
        if to is TaskState.NAVIGATE:
            problem = self._detection_problem(strict=True)
            if problem is None and self.phase is NavPhase.LOWER:
                problem = self._bscan_problem(strict=True)
            if problem is not None:
                return self._reject(f"cannot resume navigation: {problem}")
            self.phase = NavPhase.ALIGN
            self._realigning = False
            self._wp = self._p.copy()
            self._arrived_t = None
            self._moving_since = self._t
        elif to is TaskState.INSERT:
            problem = self._bscan_problem(need_ilm=False, strict=True)
            if problem is not None:
                return self._reject(f"cannot resume insertion: {problem}")
        self._paused_from = None
        self._go(to, f"resumed: {to.value}")
        return self._accept("resumed")

    def _retract(self) -> CommandReply:
        st = self.state
        if self.p_rcm is None or st in (TaskState.WAIT_ENTRY, TaskState.RETRACT, TaskState.DONE):
            return self._reject(f"retract is not available in state '{st.value}'")
        if st is TaskState.PAUSED and self._paused_from is TaskState.RETRACT:
            return self._resume()
        ins = self.s.insertion
        if self._line_o is not None and self._inserted:
            u = self._line_u
            inserted = max(0.0, float((self._p - self._line_o) @ u))
            dist = max(inserted + ins.retract_clearance_m, ins.min_retract_m)
        else:
            u = self._d.copy()
            dist = ins.min_retract_m
        self._retract_o, self._retract_u, self._retract_dist = self._p.copy(), -u, dist
        self._paused_from = None
        self._go(TaskState.RETRACT, f"retracting {dist * 1e6:.0f} µm along the needle axis")
        return self._accept("retracting")

    def notify_stop(self, stop: Stop) -> None:
        """A supervisor stop: pause a moving workflow (or mark the e-stop) so it asks the operator."""
        self._t = max(self._t, stop.t)
        if stop.code is StopCode.ESTOP:
            if self.state is not TaskState.ESTOPPED:
                self._paused_from = None
                self._go(TaskState.ESTOPPED, stop.message)
            return
        if self.state in MOTION_STATES:
            self._pause(f"supervisor stop {stop.code.value}: {stop.message}")

    # ---- the cycle ---------------------------------------------------------------------------

    def step(self, t: float, robot: RobotState, detection: MicroscopeDetection | None = None,
             bscan: BScanPerception | None = None, commands: tuple[OperatorCommand, ...] | list = ()) -> WorkflowOutput:
        """One cycle: take the new inputs (``None``: nothing new), apply ``commands``, advance."""
        del self._events[: self._delivered]
        self._delivered = 0
        self._t = max(self._t, t)
        if self._t_last is not None:
            key = self.state.value
            self.durations_s[key] = self.durations_s.get(key, 0.0) + max(0.0, t - self._t_last)
        self._t_last = t
        self._robot = robot
        pose = self.kin.measured_cp(robot.q)
        self._p, self._d = pose.p, pose.d
        self.history.add(robot.t, self._p)
        if self._hold_p is None:
            self._hold_p, self._hold_d = self._p.copy(), self._d.copy()
        new_det = detection is not None
        new_bscan = bscan is not None
        if detection is not None:
            self._det_latest = detection
            new_det = self._untrusted(detection, "microscope view") is None
            if new_det:
                self._det = detection
        if bscan is not None:
            self._bscan_latest = bscan
            new_bscan = self._untrusted(bscan, "B-scan") is None
            if new_bscan:
                self._bscan = bscan
        self._replies = [self.handle(cmd) for cmd in commands]

        if self.state is TaskState.NAVIGATE:
            self._navigate(new_det, new_bscan)
        elif self.state is TaskState.INSERT:
            hold = self._bscan_hold(inserting=True) or self._rpe_hold()
            if hold is not None and self._rpe_hold_since is not None \
                    and self._t - self._rpe_hold_since > self.s.insertion.rpe_hold_max_s:
                self._pause(f"insertion paused: {hold} for {self._t - self._rpe_hold_since:.1f} s")
                return self.output(mark_delivered=True)
            if self._hold_for_late(hold):
                return self.output(mark_delivered=True)
            problem = self._bscan_problem(need_ilm=False, inserting=True)
            if problem is not None:
                self._pause(f"insertion paused: {problem}")
            elif self._settled_at(self._line_o + self.insertion_distance_m * self._line_u):
                self._go(TaskState.INJECT, "subretinal goal reached; holding for injection")
                self._event("volume_request", "volume scan for the insertion error")
        elif self.state is TaskState.RETRACT:
            if self._settled_at(self._retract_o + self._retract_dist * self._retract_u):
                self._inserted = False
                self._go(TaskState.DONE, "retracted; trial done")
        return self.output(mark_delivered=True)

    def _navigate(self, new_det: bool, new_bscan: bool) -> None:
        nav = self.s.navigation
        late = self._detection_hold()
        if late is None:  # in either phase: the supervisor judges every deeper step, aligning ones too
            late = self._bscan_hold()
        if self._hold_for_late(late):
            return
        problem = self._detection_problem()
        if problem is None and self._bscan_latest is not None:  # the B-scan stream itself is gone
            silent = self._t - self._bscan_latest.received_t  # since arrival: a slow stream is not a dead one
            if silent > self.s.perception.bscan_stream_lost_s:
                problem = f"no B-scan perception for {silent * 1e3:.0f} ms"
        if problem is None and self.phase is NavPhase.LOWER:
            problem = self._bscan_problem()
        elif problem is None and self._bscan is not None \
                and self._t - self._moving_since > self.s.perception.late_pause_s:
            # Aligning needs no B-scan, but its moves are not all level: once the trusted one is past what
            # the hold covers, the supervisor would stop the next slightly deeper step; pause instead.
            problem = self._bscan_problem(need_ilm=False)
        if problem is not None:
            self._pause(f"navigation paused: {problem}")
            return
        if new_det:
            det = self._det
            p_cap = self.history.at(det.capture_t)
            step = self.servo.update(np.asarray(det.tip_px, float), p_cap)
            if step.jacobian_updated:
                self._event("jacobian", "image Jacobian updated", J=self.servo.jacobian.J.tolist())
            err = float(np.linalg.norm(step.error_px))
            self._err_px = err
            if self.phase is NavPhase.ALIGN:
                done_px = max(0.0, nav.realign_px - nav.realign_hysteresis_px) if self._realigning else nav.align_px
                if err <= done_px:
                    self._wp = np.array([p_cap[0], p_cap[1], self._wp[2]])
                    self.phase = NavPhase.LOWER
                    self._realigning = False
                    self._arrived_t = None
                    self.message = f"aligned ({err:.2f} px); lowering towards the retina"
                    self._event("info", self.message)
                else:
                    self._wp = np.array([step.waypoint_xy[0], step.waypoint_xy[1], self._wp[2]])
            elif err > nav.realign_px:
                self.phase = NavPhase.ALIGN
                self._realigning = True
                self._wp = np.array([step.waypoint_xy[0], step.waypoint_xy[1], self._wp[2]])
                self.message = f"pixel error {err:.2f} px; realigning"
                self._event("info", self.message)
        if self.phase is NavPhase.LOWER:
            b = self._bscan
            to_ilm = b.tip_to_ilm_m() if new_bscan and b is not None else None
            if to_ilm is not None and self.history.covers(b.capture_t):
                # The retina came up (eye motion) under a waypoint set from an older B-scan: the depth floor
                # now keeps the tip from reaching it, so it would never count as reached.  Raising is safe.
                z_hover = float(self.history.at(b.capture_t)[2]) - (to_ilm - nav.hover_m)
                if self._wp[2] < z_hover - nav.depth_tol_m:
                    self._wp = np.array([self._wp[0], self._wp[1], z_hover])
                    self._arrived_t = None
            if self._arrived_t is None and self._settled_at(self._wp):
                self._arrived_t = self._t
            if new_bscan and self._arrived_t is not None and b.capture_t >= self._arrived_t:
                tip_to_ilm = b.tip_to_ilm_m()
                if tip_to_ilm is None:
                    self._pause("navigation paused: no ILM segmentation below the needle tip")
                    return
                remaining = tip_to_ilm - nav.hover_m
                if abs(remaining) <= nav.depth_tol_m:
                    if self._err_px is not None and self._err_px <= nav.align_px:
                        self.phase = None
                        self._go(TaskState.WAIT_BSCAN_GOAL,
                                 f"{tip_to_ilm * 1e6:.0f} µm above the ILM; click the subretinal goal in the B-scan")
                    return
                z_cap = self.history.at(b.capture_t)[2]
                dz = float(np.clip(remaining, -nav.lower_step_m, nav.lower_step_m))
                self._wp = np.array([self._wp[0], self._wp[1], z_cap - dz])
                self._arrived_t = None

    # ---- outputs -----------------------------------------------------------------------------

    def _depth_limit(self) -> HalfSpace | None:
        """While navigating: a plane halfway between the hover height and the ILM (from the
        latest B-scan, ILM depth ~ along -Z) and, while aligning in XY, one just below the waypoint's
        height (lateral moves never lower the tip); while inserting: just past the insertion end."""
        if self.state is TaskState.NAVIGATE:
            floors: list[float] = []  # lowest allowed tip height (m); the highest one binds
            if self._bscan is not None:
                to_ilm = self._bscan.tip_to_ilm_m()
                p_cap = self.history.at(self._bscan.capture_t)
                if to_ilm is not None and p_cap is not None:
                    floors.append(p_cap[2] - to_ilm + 0.5 * self.s.navigation.hover_m)
            if self.phase is NavPhase.ALIGN and self._wp is not None:
                floors.append(float(self._wp[2]) - self.s.navigation.align_floor_m)
            if floors:
                return HalfSpace(-_Z, -max(floors))
        if self.state is TaskState.INSERT and self._line_o is not None:
            end = self.insertion_distance_m + self.s.insertion.reach_tol_m
            return HalfSpace(self._line_u.copy(), float(self._line_u @ self._line_o) + end)
        return None

    def _target(self) -> MotionTarget:
        st = self.state
        if self._waiting is not None:
            return MotionTarget.hold(self._hold_p, self.p_rcm, direction=self._hold_d)
        if st is TaskState.NAVIGATE:
            return MotionTarget(MotionMode.MOVE, self._wp.copy(), self.p_rcm, depth_limit=self._depth_limit())
        if st is TaskState.INSERT:
            return MotionTarget.along_line(MotionMode.INSERT, self._line_o, self._line_u, self.insertion_distance_m,
                                           self.p_rcm, self._depth_limit())
        if st is TaskState.RETRACT:
            return MotionTarget.along_line(MotionMode.RETRACT, self._retract_o, self._retract_u, self._retract_dist,
                                           self.p_rcm)
        return MotionTarget.hold(self._hold_p, self.p_rcm, direction=self._hold_d)

    def _waiting_for(self) -> str:
        st = self.state
        if st is TaskState.WAIT_ENTRY:
            return "operator: insert the needle through the sclera, then confirm entry"
        if st is TaskState.WAIT_MICROSCOPE_GOAL:
            return "operator: start navigation" if self.goal_px is not None else "operator: click the goal in the microscope view"
        if st is TaskState.WAIT_BSCAN_GOAL:
            return "operator: start insertion" if self.bscan_goal is not None else "operator: click the subretinal goal in the B-scan"
        if st is TaskState.INJECT:
            return "operator: inject, then retract"
        if st is TaskState.DONE:
            return "operator: new trial"
        if st is TaskState.PAUSED:
            return f"operator: resume, retract or abort ({self._pause_reason})"
        if st is TaskState.ABORTED:
            return "operator: retract or start a new trial"
        if st is TaskState.ESTOPPED:
            if self.p_rcm is None:  # the UI keys its button hints on these words: no 'entry' here
                return "operator: check the robot and the eye, then reset the e-stop (the workflow restarts at needle insertion)"
            return "operator: check the robot and the eye, then reset the e-stop (the robot keeps holding; retract afterwards)"
        return ""

    def _remaining(self) -> float | None:
        if self.state is TaskState.INSERT and self._line_o is not None:
            return float(self.insertion_distance_m - (self._p - self._line_o) @ self._line_u)
        return None

    def output(self, mark_delivered: bool = False) -> WorkflowOutput:
        """The current outputs; events: those of the latest step plus any emitted since.

        ``step`` (and the loop, after a supervisor stop) marks the events it returns as delivered,
        so the next step does not repeat them; any other caller just looks.
        """
        if mark_delivered:
            self._delivered = len(self._events)
        st = self.state
        inside = st in (TaskState.INSERT, TaskState.INJECT, TaskState.RETRACT) or self._inserted
        to_ilm = self._bscan.tip_to_ilm_m() if self._bscan is not None else None
        return WorkflowOutput(
            t=self._t,
            state=st,
            phase=self.phase.value if (st is TaskState.NAVIGATE and self.phase is not None) else "",
            waiting_for=self._waiting_for(),
            message=self.message,
            target=self._target(),
            events=tuple(self._events),
            requires_microscope=st is TaskState.NAVIGATE and self._waiting is None,
            allow_below_ilm=bool(inside),
            p_rcm=None if self.p_rcm is None else self.p_rcm.copy(),
            microscope_goal_px=None if self.goal_px is None else self.goal_px.copy(),
            bscan_goal_px=None if self.bscan_goal is None else self.bscan_goal.copy(),
            pixel_error_px=self._err_px,
            tip_to_ilm_m=to_ilm,
            tip_to_goal_m=self._remaining(),
            insertion_distance_m=self.insertion_distance_m,
            durations_s=dict(self.durations_s),
            jacobian_px_per_m=self.servo.jacobian.J.copy(),
            replies=tuple(self._replies),
        )
