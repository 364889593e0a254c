"""Navigation above the retina: align the tip with the microscope goal, then lower it to hover.

Two phases (paper, Sec. III):

``align``  2D visual servoing in the robot's XY plane with the Broyden image Jacobian
           (``servo.VisualServo2D``): each trusted microscope detection, paired with the robot pose
           at its capture, moves the XY waypoint; aligned at ``align_px`` of pixel error.
``lower``  steps along -Z, each one sized from a trusted B-scan captured after the previous step
           settled, until the tip is ``hover_m`` (30 µm) above the ILM point below it; a pixel error
           above ``realign_px`` goes back to aligning, until it is back under
           ``realign_px - realign_hysteresis_px``.

``recover`` the microscope view lost the needle (glare, defocus, a detection refused for contradicting
           the robot's motion): back off ``recover_backoff_m`` along the needle's axis, then move back in XY
           (rising a little, never deeper) to where the tip was when the microscope last saw it confidently, and
           look again; a trusted detection captured after the back-off began resumes aligning from there,
           none within ``recover_timeout_s`` (plus ``recover_retrace_s`` with a retrace) pauses for the
           operator (at most ``max_recoveries`` per trial).  B-scans that keep missing the needle start the
           same recovery before a pause: the microscope's tip may be a spot that is no needle (a glare
           beside the optic disc), and only moving the needle tells (``motion_check``); then only a detection
           captured once the recovery's motion ended counts as the needle found.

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
from services.robot.logic.workflow_trust import PerceptionTrust

_Z = np.array([0.0, 0.0, 1.0])
RECOVER_OVERSHOOT_M = 25e-6  # a recovery's line may end this far past its end (the MPC's overshoot)


class Navigation:
    """The microscope goal, the navigation phase and the waypoint the MPC moves the tip to."""

    def __init__(self, core: WorkflowCore, trust: PerceptionTrust) -> None:
        self.core = core
        self.trust = trust
        self.servo = VisualServo2D(core.s.servo)
        self.phase: NavPhase | None = None
        self.moving_since = -math.inf  # when navigation last started or resumed
        self.new_trial()

    def new_trial(self) -> None:
        self.goal_px: np.ndarray | None = None
        self.wp: np.ndarray | None = None
        self.arrived_t: float | None = None  # when the tip settled at the current lowering waypoint
        self.err_px: float | None = None
        self.realigning = False  # aligning again after the error passed realign_px while lowering
        self.recoveries = 0
        self.recover_since = -math.inf
        self.recover_reason = ""
        self.recover_from: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.zeros(3))  # line start, direction
        self.recover_backed = False  # the back-off reached its end
        self.recover_to: np.ndarray | None = None  # the retrace's end (after the back-off), if any
        self.recover_line = np.zeros(3)  # the retrace: from where the back-off ended to recover_to
        self.recover_held = False  # the recovery's motion ended: holding still there
        self.recover_held_t = math.inf  # ... since then
        self.recover_hold_p = np.zeros(3)  # ... where
        self.recover_after_motion = False  # only a detection captured after the motion ended ends the recovery
        self.recover_deadline = math.inf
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
            can_recover = self.recoveries < self.core.s.navigation.max_recoveries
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

    def _start_recover(self, reason: str, after_motion: bool = False) -> None:
        """``after_motion``: only a detection captured once the recovery's motion ended counts as the needle found
        (the motion check has then seen whether the microscope's tip moves with the robot)."""
        core, nav = self.core, self.core.s.navigation
        self.phase = NavPhase.RECOVER
        self.recoveries += 1
        core.count("microscope_backoff")
        self.recover_since, self.recover_reason = core.t, reason
        self.recover_from = (cast(np.ndarray, core.p).copy(), -cast(np.ndarray, core.d))
        self.recover_backed = self.recover_held = False
        self.recover_after_motion, self.recover_held_t = after_motion, math.inf
        self.recover_to = None
        self.recover_deadline = core.t + nav.recover_timeout_s
        core.message = f"{reason}: backing off {nav.recover_backoff_m * 1e6:.0f} µm along the needle to look again"
        core.event("recover", core.message)

    def _recover_step(self, new_det: bool) -> None:
        core, nav = self.core, self.core.s.navigation
        det = self.trust.det
        since = self.recover_held_t if self.recover_after_motion else self.recover_since
        if new_det and det is not None and det.capture_t >= since:
            self.realign()
            self.wp = cast(np.ndarray, core.p).copy()
            self.arrived_t = None
            self.moving_since = core.t
            core.message = "found the needle again in the microscope view; aligning"
            core.event("info", core.message)
            if self.trust.bscan_hold(moving_since=self.moving_since) is None:
                self._servo(det)  # else standing still until a B-scan shows the needle (a move would be deeper)
            return
        if not self.recover_backed and self._line_done():
            self.recover_backed = True
            self.recover_to = self._retrace_to(self.recover_from[0], cast(np.ndarray, core.p))
            if self.recover_to is None:
                self._hold_recovery()  # backed off: stand still (no servo corrections) while looking
            else:
                self.recover_deadline += nav.recover_retrace_s
                core.message = f"{self.recover_reason}: moving back to where the microscope last saw the needle"
                core.event("recover", core.message)
        elif self.recover_to is not None and not self.recover_held and self._line_done():
            self._hold_recovery()
        elif self.recover_held:  # raised with a tip that still rises: stopping, it does not come back down
            self.recover_hold_p[2] = max(self.recover_hold_p[2], float(cast(np.ndarray, core.p)[2]))
        if core.t > self.recover_deadline:
            retraced = " and moved back to where it was last seen" if self.recover_to is not None else ""
            core.pause(
                f"navigation paused: {self.recover_reason} (backed off {nav.recover_backoff_m * 1e6:.0f} µm{retraced} "
                f"and looked again for {nav.recover_timeout_s:.1f} s)"
            )
            self.realign()  # resuming starts with aligning

    def _line_done(self) -> bool:
        """The recovery's line is done: the tip stands still at its end or past it."""
        core, nav = self.core, self.core.s.navigation
        o, u, end = self._recover_line()
        p = cast(np.ndarray, core.p)
        past = float((p - o) @ u) >= float((end - o) @ u) - nav.reach_tol_m  # the end moves with an overshoot
        return (
            past
            and float(np.linalg.norm(p - end)) <= nav.reach_tol_m + RECOVER_OVERSHOOT_M
            and (core.history.speed() <= nav.settle_speed_m_s)
        )

    def _hold_recovery(self) -> None:
        """The recovery's motion ended: hold where the tip is (not where the line ended: settling back there after
        an overshoot would be deeper)."""
        self.recover_held, self.recover_held_t = True, self.core.t
        self.recover_hold_p = cast(np.ndarray, self.core.p).copy()

    def _recover_line(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The recovery's current line: origin, unit direction and end (the back-off's, then the retrace's, which
        starts where the back-off ended)."""
        if self.recover_to is None:
            o, u = self.recover_from
            length = self.core.s.navigation.recover_backoff_m
        else:
            o, length = self.recover_to - self.recover_line, float(np.linalg.norm(self.recover_line))
            u = self.recover_line / length
        # A tip that overshot the end (the line rises) stays where it is, up to this far: settling back is deeper.
        progress = float((cast(np.ndarray, self.core.p) - o) @ u)
        return o, u, o + float(np.clip(progress, length, length + RECOVER_OVERSHOOT_M)) * u

    def _retrace_to(self, lost: np.ndarray, backed: np.ndarray) -> np.ndarray | None:
        """Where the retrace ends: the confidently seen XY, a little above the backed-off height, if that lies far
        enough from where the needle was lost (``lost``) to see it anew."""
        nav = self.core.s.navigation
        if not nav.recover_retrace or self.seen_well_xy is None or not self.trust.far_from_tissue(self.trust.bscan):
            return None  # near tissue a lateral move needs fresh B-scans (its pivoting dips the tip by microns)
        dist = float(np.linalg.norm(self.seen_well_xy - lost[:2]))
        if not nav.recover_retrace_min_m <= dist <= nav.recover_retrace_max_m:
            return None
        level = float(np.linalg.norm(self.seen_well_xy - backed[:2]))
        to = np.array([self.seen_well_xy[0], self.seen_well_xy[1], backed[2] + nav.recover_retrace_rise * level])
        self.recover_line = to - backed
        return to

    def _servo(self, det: MicroscopeDetection) -> None:
        """A trusted detection: update the image Jacobian and the XY waypoint, switch phase on the error."""
        nav, core = self.core.s.navigation, self.core
        p_cap = cast(np.ndarray, core.history.at(det.capture_t))  # the history holds this cycle's pose
        if det.confidence >= nav.recover_retrace_confidence:
            self.seen_well_xy = p_cap[:2].copy()
        step = self.servo.update(np.asarray(det.tip_px, float), p_cap)
        if step.jacobian_updated:
            core.event("jacobian", "image Jacobian updated", J=self.servo.jacobian.J.tolist())
        err = float(np.linalg.norm(step.error_px))
        self.err_px = err
        if self.phase is NavPhase.ALIGN:
            done_px = max(0.0, nav.realign_px - nav.realign_hysteresis_px) if self.realigning else nav.align_px
            if err <= done_px:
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
            # Straight back along the axis, then (retracing) on a line that rises as it goes; never deeper than the
            # tip is now, holding included: the recovery runs on B-scans of any age, and the supervisor stops any
            # deeper motion (an overshoot settling back) on one over 0.5 s old near tissue.
            o, u, end = self._recover_line()
            floor = HalfSpace(-_Z, -float(cast(np.ndarray, self.core.p)[2]))
            if self.recover_held:
                return MotionTarget.hold(
                    self.recover_hold_p.copy(), self.core.p_rcm, direction=-self.recover_from[1], depth_limit=floor
                )
            return MotionTarget.along_line(
                MotionMode.RETRACT, o, u, float((end - o) @ u), self.core.p_rcm, depth_limit=floor
            )
        return MotionTarget(
            MotionMode.MOVE, cast(np.ndarray, self.wp).copy(), self.core.p_rcm, depth_limit=self.depth_limit()
        )
