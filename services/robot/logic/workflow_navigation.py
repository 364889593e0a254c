"""Navigation above the retina: align the tip with the microscope goal, then lower it to hover.

Two phases (paper, Sec. III):

``align``  2D visual servoing in the robot's XY plane with the Broyden image Jacobian
           (``servo.VisualServo2D``): each trusted microscope detection, paired with the robot pose
           at its capture, moves the XY waypoint; aligned at ``align_px`` of pixel error.  A tip placed
           from the base across a glare (``MicroscopeDetection.estimated``) moves the waypoint but
           neither updates the Jacobian nor counts as aligned; one placed from a B-scan that shows it
           (``from_bscan``) counts as aligned.
``lower``  steps along -Z, each one sized from a trusted B-scan captured after the previous step
           settled, until the tip is ``hover_m`` (30 µm) above the ILM point below it; a pixel error
           above ``realign_px`` goes back to aligning, until it is back under
           ``realign_px - realign_hysteresis_px``.

``recover`` navigation started while the microscope does not see the tip: the recovery looks around the
           start for it (a search); or the microscope view lost the needle (glare, defocus, a detection refused for contradicting
           the robot's motion), or the B-scans keep missing it: ``workflow_recovery.Recovery`` backs the
           needle off along its axis, retraces to where the microscope last saw it confidently and looks
           again (at most ``max_recoveries`` per trial); found, navigation aligns from there, else it
           pauses for the operator.  B-scans that miss the needle may mean the microscope's tip is a spot
           that is no needle (a glare beside the optic disc), which only moving the needle tells
           (``motion_check``).

Each cycle first asks perception trust whether to hold for a late perception or pause; aligning
needs no B-scan, but once its trusted B-scan is past what the hold covers, the next slightly
deeper step would be stopped by the supervisor, so navigation pauses instead.  The depth limit
handed to the MPC keeps the tip above the hover height's midpoint to the ILM and, while aligning,
from sinking below the waypoint's height.
"""

from __future__ import annotations

import math
from typing import cast

import numpy as np

from services.robot.logic.servo import VisualServo2D
from services.robot.logic.types import BScanPerception, HalfSpace, MicroscopeDetection, MotionMode, MotionTarget
from services.robot.logic.workflow_core import NavPhase, TaskState, WorkflowCore
from services.robot.logic.workflow_recovery import Outcome, Recovery
from services.robot.logic.workflow_trust import PerceptionTrust

_Z = np.array([0.0, 0.0, 1.0])


class Navigation:
    """The microscope goal, the navigation phase and the waypoint the MPC moves the tip to."""

    def __init__(self, core: WorkflowCore, trust: PerceptionTrust) -> None:
        self.core = core
        self.trust = trust
        self.servo = VisualServo2D(core.s.servo)
        self.phase: NavPhase | None = None
        self.moving_since = -math.inf  # when navigation last started or resumed
        self.recovery = Recovery(core, trust)
        self.new_trial()

    def new_trial(self) -> None:
        self.goal_px: np.ndarray | None = None
        self.wp: np.ndarray | None = None
        self.arrived_t: float | None = None  # when the tip settled at the current lowering waypoint
        self.err_px: float | None = None
        self.realigning = False  # aligning again after the error passed realign_px while lowering
        self.recovery.new_trial()
        self.seen_well_xy: np.ndarray | None = None  # tip XY when the microscope last saw it confidently

    def set_goal(self, u: float, v: float) -> None:
        self.goal_px = np.array([u, v])
        self.servo.set_goal(self.goal_px)

    def realign(self) -> None:
        self.phase = NavPhase.ALIGN
        self.realigning = False

    def begin(self) -> None:
        """Start (or resume) navigation: align from where the tip is now."""
        self.realign()
        self.wp = cast(np.ndarray, self.core.p).copy()
        self.arrived_t = None
        self.moving_since = self.core.t

    # ---- the cycle ---------------------------------------------------------------------------

    def step(self, new_det: bool, new_bscan: bool) -> None:
        """One navigation cycle; ``new_det``/``new_bscan``: a trusted perception arrived this cycle."""
        trust = self.trust
        if self.phase is NavPhase.RECOVER:
            self._recover_step(new_det)
            return
        late = trust.detection_hold()
        lost = trust.detection_problem()
        # In either phase: the supervisor judges every deeper step, aligning ones too.  A microscope that lost
        # the needle is no reason to wait for the B-scan (the scan plane follows the microscope).
        if late is None and lost is None:
            late = trust.bscan_hold(moving_since=self.moving_since)
        stream_lost = self._bscan_stream_lost()  # no hold waits for a stream that stopped
        if stream_lost is None and self.core.hold_for_late(late):
            return
        problem = stream_lost or lost or self._bscan_problem()
        if problem is not None:
            can_recover = self.recovery.available
            if lost is not None and can_recover:
                self._start_recover(lost)
            elif stream_lost is None and can_recover and self._bscans_lost_needle():
                # The B-scans planned at the microscope's tip keep missing the needle: the plane is off, or the
                # microscope's tip is a spot that is no needle (a glare), which only the robot's motion tells.
                self._start_recover(problem, after_motion=True)
            else:
                self.core.pause(f"navigation paused: {problem}")
            return
        if new_det:
            self._servo(cast(MicroscopeDetection, trust.det))  # new_det: a trusted one arrived
        if self.phase is NavPhase.LOWER:
            self._lower(new_bscan)

    def _bscan_problem(self) -> str | None:
        """Why navigation cannot go on with the B-scans it has, or None."""
        core, trust, ps = self.core, self.trust, self.core.s.perception
        if self.phase is NavPhase.LOWER:
            return trust.bscan_problem()
        if core.t - self.moving_since > ps.late_pause_s:
            # Aligning needs no B-scan, but its moves are not all level: once the trusted one (or none at all)
            # is past what the hold covers, the supervisor would stop the next slightly deeper step; pause instead.
            return trust.bscan_problem(need_ilm=False)
        return None

    def _bscan_stream_lost(self) -> str | None:
        """The B-scan stream itself is gone (judged since arrival: a slow stream is not a dead one)."""
        core, latest = self.core, self.trust.bscan_latest
        if latest is None:
            return None
        silent = core.t - latest.received_t
        if silent > core.s.perception.bscan_stream_lost_s:
            return f"no B-scan perception for {silent * 1e3:.0f} ms"
        return None

    def _bscans_lost_needle(self) -> bool:
        """B-scans keep coming, and the newest did not show the needle."""
        latest = self.trust.bscan_latest
        return latest is not None and self.trust.untrusted(latest, "B-scan") is not None

    def begin_search(self, reason: str) -> None:
        """Start navigation by looking for a tip the microscope does not see (``Recovery.start_search``)."""
        self.begin()
        self.phase = NavPhase.RECOVER
        self.recovery.start_search(reason)

    def _start_recover(self, reason: str, after_motion: bool = False) -> None:
        self.phase = NavPhase.RECOVER
        self.recovery.start(reason, self.seen_well_xy, after_motion=after_motion)

    def _recover_step(self, new_det: bool) -> None:
        outcome = self.recovery.step(new_det)
        if outcome is Outcome.FOUND:
            core = self.core
            self.realign()
            self.wp = cast(np.ndarray, core.p).copy()
            self.arrived_t = None
            self.moving_since = core.t
            core.message = "found the needle again in the microscope view; aligning"
            core.event("info", core.message)
            if self.trust.bscan_hold(moving_since=self.moving_since) is None:
                self._servo(self.recovery.found_by())  # else standing still until a B-scan shows the needle
        elif outcome is Outcome.GAVE_UP:
            self.realign()  # resuming starts with aligning

    def _servo(self, det: MicroscopeDetection) -> None:
        """A trusted detection: update the image Jacobian and the XY waypoint, switch phase on the error."""
        nav, core = self.core.s.navigation, self.core
        p_cap = cast(np.ndarray, core.history.at(det.capture_t))  # the history holds this cycle's pose
        if det.confidence >= nav.recover_retrace_confidence and not det.estimated:
            self.seen_well_xy = p_cap[:2].copy()
        step = self.servo.update(np.asarray(det.tip_px, float), p_cap, learn=not det.estimated)
        if step.jacobian_updated:
            core.event("jacobian", "image Jacobian updated", J=self.servo.jacobian.J.tolist())
        err = float(np.linalg.norm(step.error_px))
        self.err_px = err
        if self.phase is NavPhase.ALIGN:
            done_px = max(0.0, nav.realign_px - nav.realign_hysteresis_px) if self.realigning else nav.align_px
            if err <= done_px and (det.from_bscan or not det.estimated):  # on a tip seen in either view
                self.wp = np.array([p_cap[0], p_cap[1], cast(np.ndarray, self.wp)[2]])
                self.phase = NavPhase.LOWER
                self.realigning = False
                self.arrived_t = None
                core.message = f"aligned ({err:.2f} px); lowering towards the retina"
                core.event("info", core.message)
            else:
                self.wp = np.array([step.waypoint_xy[0], step.waypoint_xy[1], cast(np.ndarray, self.wp)[2]])
        elif err > nav.realign_px:
            self.phase = NavPhase.ALIGN
            self.realigning = True
            self.wp = np.array([step.waypoint_xy[0], step.waypoint_xy[1], cast(np.ndarray, self.wp)[2]])
            core.message = f"pixel error {err:.2f} px; realigning"
            core.event("info", core.message)

    def _lower(self, new_bscan: bool) -> None:
        """Lowering: size the next step along -Z from a B-scan captured after the tip settled."""
        nav, core = self.core.s.navigation, self.core
        b = self.trust.bscan
        to_ilm = b.tip_to_ilm_m() if new_bscan and b is not None else None
        if to_ilm is not None and core.history.covers(cast(BScanPerception, b).capture_t):  # to_ilm: b is set
            # The retina came up (eye motion) under a waypoint set from an older B-scan: the depth floor
            # now keeps the tip from reaching it, so it would never count as reached.  Raising is safe.
            z_hover = float(cast(np.ndarray, core.history.at(cast(BScanPerception, b).capture_t))[2]) - (
                to_ilm - nav.hover_m
            )
            wp = cast(np.ndarray, self.wp)  # set when navigation began
            if wp[2] < z_hover - nav.depth_tol_m:
                self.wp = np.array([wp[0], wp[1], z_hover])
                self.arrived_t = None
        if self.arrived_t is None and core.settled_at(cast(np.ndarray, self.wp)):
            self.arrived_t = core.t
        if new_bscan and self.arrived_t is not None and cast(BScanPerception, b).capture_t >= self.arrived_t:
            b = cast(BScanPerception, b)  # new_bscan: a trusted B-scan arrived this cycle
            tip_to_ilm = b.tip_to_ilm_m()
            if tip_to_ilm is None:
                core.pause("navigation paused: no ILM segmentation below the needle tip")
                return
            remaining = tip_to_ilm - nav.hover_m
            if abs(remaining) <= nav.depth_tol_m:
                if self.err_px is not None and self.err_px <= nav.align_px:
                    self.phase = None
                    core.go(
                        TaskState.WAIT_BSCAN_GOAL,
                        f"{tip_to_ilm * 1e6:.0f} µm above the ILM; click the subretinal goal in the B-scan",
                    )
                return
            z_cap = cast(np.ndarray, core.history.at(b.capture_t))[2]
            dz = float(np.clip(remaining, -nav.lower_step_m, nav.lower_step_m))
            wp = cast(np.ndarray, self.wp)
            self.wp = np.array([wp[0], wp[1], z_cap - dz])
            self.arrived_t = None

    # ---- outputs -----------------------------------------------------------------------------

    def depth_limit(self) -> HalfSpace | None:
        """A plane halfway between the hover height and the ILM (from the trusted B-scan, ILM depth ~ along
        -Z) and, while aligning in XY, one just below the waypoint's height (lateral moves never lower the
        tip); the highest one binds."""
        nav, trust = self.core.s.navigation, self.trust
        floors: list[float] = []  # lowest allowed tip height (m)
        if trust.bscan is not None:
            to_ilm = trust.bscan.tip_to_ilm_m()
            p_cap = self.core.history.at(trust.bscan.capture_t)
            if to_ilm is not None and p_cap is not None:
                floors.append(p_cap[2] - to_ilm + 0.5 * nav.hover_m)
        if self.phase is NavPhase.ALIGN and self.wp is not None:
            floors.append(float(self.wp[2]) - nav.align_floor_m)
        if floors:
            return HalfSpace(-_Z, -max(floors))
        return None

    def target(self) -> MotionTarget:
        if self.phase is NavPhase.RECOVER:
            return self.recovery.target()
        return MotionTarget(
            MotionMode.MOVE, cast(np.ndarray, self.wp).copy(), self.core.p_rcm, depth_limit=self.depth_limit()
        )
