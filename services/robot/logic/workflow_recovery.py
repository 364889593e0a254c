"""Navigation's recovery: the microscope view lost the needle, so move it and look again.

A recovery backs the needle off ``recover_backoff_m`` along its axis; far from the retina it then
retraces (rising a little, never deeper) to the XY where the microscope last saw the tip confidently,
if that lies ``recover_retrace_min_m``..``recover_retrace_max_m`` from where the needle was lost.  Once
its motion ended it holds there (at the tip's height, ratcheted up while the tip still rises) and
looks.  A trusted detection captured after the recovery began, or, for one started because the
B-scans kept missing the needle, after its motion ended, counts as the needle found; none by the
deadline (``recover_timeout_s``, plus ``recover_retrace_s`` with a retrace) gives up.

A *search* looks around instead: started when navigation is started while the microscope does not see
the tip at all (a glare over it at the start pose), it visits the ``search_offsets_m`` around the start one
after the other, each higher above the start than ``search_rise`` times its XY distance from it, and holds
``search_look_s`` at each (a leg from a point as high climbs ``recover_retrace_rise`` of its length); a trusted detection captured since the search began ends it, none after the
last point gives up.

Every line it moves on ends where the tip stands still at its end or up to ``RECOVER_OVERSHOOT_M``
past it (settling back after an overshoot would move deeper), and every target keeps the tip from
going deeper than it is now: the recovery runs on B-scans of any age.
"""

from __future__ import annotations

import enum
import math
from typing import cast

import numpy as np

from services.robot.logic.types import HalfSpace, MicroscopeDetection, MotionMode, MotionTarget
from services.robot.logic.workflow_core import WorkflowCore
from services.robot.logic.workflow_trust import PerceptionTrust

_Z = np.array([0.0, 0.0, 1.0])
RECOVER_OVERSHOOT_M = 25e-6  # a recovery's line may end this far past its end (the MPC's overshoot)


class Outcome(enum.Enum):
    FOUND = "found"  # a detection that ends the recovery arrived
    GAVE_UP = "gave_up"  # none by the deadline: paused for the operator


class Recovery:
    """One trial's recoveries: the running one's line, hold and deadline, and how many were started."""

    def __init__(self, core: WorkflowCore, trust: PerceptionTrust) -> None:
        self.core = core
        self.trust = trust
        self.new_trial()

    def new_trial(self) -> None:
        self.count = 0
        self.since = -math.inf
        self.reason = ""
        self.start_line: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.zeros(3))  # back-off origin, direction
        self.backed = False  # the back-off reached its end
        self.retrace_end: np.ndarray | None = None  # the retrace's end (after the back-off), if any
        self.retrace = np.zeros(3)  # the retrace: from where the back-off ended to retrace_end
        self.held = False  # the motion ended: holding still there
        self.held_t = math.inf  # ... since then
        self.hold_p = np.zeros(3)  # ... where
        self.after_motion = False  # only a detection captured after the motion ended ends the recovery
        self.deadline = math.inf
        self.seen_well_xy: np.ndarray | None = None  # where the retrace goes, fixed at the start
        self.search_points: list[np.ndarray] | None = None  # a search's points still to visit (None: no search)
        self.searches = 0

    @property
    def available(self) -> bool:
        return self.count < self.core.s.navigation.max_recoveries

    @property
    def search_available(self) -> bool:
        """One search per trial: a start with the tip unseen."""
        nav = self.core.s.navigation
        return nav.start_search and bool(nav.search_offsets_m) and self.searches == 0

    def start(self, reason: str, seen_well_xy: np.ndarray | None, after_motion: bool = False) -> None:
        """``seen_well_xy``: the tip's XY when the microscope last saw it confidently; ``after_motion``: only a
        detection captured once the motion ended counts as the needle found (the motion check has then seen
        whether the microscope's tip moves with the robot)."""
        core, nav = self.core, self.core.s.navigation
        self.count += 1
        core.count("microscope_backoff")
        self.since, self.reason = core.t, reason
        self.start_line = (cast(np.ndarray, core.p).copy(), -cast(np.ndarray, core.d))
        self.backed = self.held = False
        self.after_motion, self.held_t = after_motion, math.inf
        self.retrace_end = None
        self.seen_well_xy = None if seen_well_xy is None else seen_well_xy.copy()
        self.deadline = core.t + nav.recover_timeout_s
        self.search_points = None
        core.message = f"{reason}: backing off {nav.recover_backoff_m * 1e6:.0f} µm along the needle to look again"
        core.event("recover", core.message)

    def start_search(self, reason: str) -> None:
        """Look for the unseen tip from the points around where it is now."""
        core, nav = self.core, self.core.s.navigation
        self.searches += 1
        core.count("microscope_search")
        p0 = cast(np.ndarray, core.p).copy()
        self.since, self.reason = core.t, reason
        self.start_line = (p0, -cast(np.ndarray, core.d))
        self.backed, self.after_motion, self.deadline = True, False, math.inf
        self.seen_well_xy = None
        self.search_points = [
            p0 + np.array([dx, dy, nav.search_rise * math.hypot(dx, dy)]) for dx, dy in nav.search_offsets_m
        ]
        self._next_leg()
        core.message = f"{reason}: looking for it from {len(nav.search_offsets_m)} points around the start"
        core.event("recover", core.message)

    def step(self, new_det: bool) -> Outcome | None:
        """One cycle: FOUND when a detection ends the recovery; GAVE_UP once it paused for the operator."""
        core, nav = self.core, self.core.s.navigation
        det = self.trust.det
        since = self.held_t if self.after_motion else self.since
        if new_det and det is not None and not det.estimated and det.capture_t >= since:
            self.search_points = None
            return Outcome.FOUND
        if self.search_points is not None:
            return self._search_step()
        if not self.backed and self._line_done():
            self.backed = True
            self.retrace_end = self._retrace_end(self.start_line[0], cast(np.ndarray, core.p))
            if self.retrace_end is None:
                self._hold()  # backed off: stand still (no servo corrections) while looking
            else:
                self.deadline += nav.recover_retrace_s
                core.message = f"{self.reason}: moving back to where the microscope last saw the needle"
                core.event("recover", core.message)
        elif self.retrace_end is not None and not self.held and self._line_done():
            self._hold()
        elif self.held:  # raised with a tip that still rises: stopping, it does not come back down
            self.hold_p[2] = max(self.hold_p[2], float(cast(np.ndarray, core.p)[2]))
        if core.t > self.deadline:
            retraced = " and moved back to where it was last seen" if self.retrace_end is not None else ""
            core.pause(
                f"navigation paused: {self.reason} (backed off {nav.recover_backoff_m * 1e6:.0f} µm{retraced} "
                f"and looked again for {nav.recover_timeout_s:.1f} s)"
            )
            return Outcome.GAVE_UP
        return None

    def _search_step(self) -> Outcome | None:
        core, nav = self.core, self.core.s.navigation
        points = cast(list[np.ndarray], self.search_points)
        if not self.held and (self._line_done() or core.t > self.deadline):
            self._hold()
        elif self.held:
            self.hold_p[2] = max(self.hold_p[2], float(cast(np.ndarray, core.p)[2]))
            if core.t - self.held_t >= nav.search_look_s:
                if points:
                    self._next_leg()
                else:
                    self.search_points = None
                    radius = max(math.hypot(dx, dy) for dx, dy in nav.search_offsets_m)
                    core.pause(
                        f"navigation paused: {self.reason} (looked for it from {len(nav.search_offsets_m)} points "
                        f"up to {radius * 1e6:.0f} µm around the start)"
                    )
                    return Outcome.GAVE_UP
        return None

    def _next_leg(self) -> None:
        """Move on to the search's next point, from where the tip is."""
        core, nav = self.core, self.core.s.navigation
        to = cast(list[np.ndarray], self.search_points).pop(0)
        p = cast(np.ndarray, core.p)
        climb = nav.recover_retrace_rise * float(np.hypot(*(to[:2] - p[:2])))  # rising: the pivot's dip stays up
        to = np.array([to[0], to[1], max(float(to[2]), float(p[2]) + climb)])
        self.retrace, self.retrace_end = to - p, to
        self.held, self.held_t = False, math.inf
        self.deadline = core.t + nav.search_leg_s

    def found_by(self) -> MicroscopeDetection:
        """The detection that ended the recovery (after ``step`` returned FOUND)."""
        return cast(MicroscopeDetection, self.trust.det)

    def target(self) -> MotionTarget:
        """Straight back along the axis, then (retracing) on a line that rises as it goes; never deeper than the
        tip is now, holding included: the supervisor stops any deeper motion (an overshoot settling back) on a
        B-scan over 0.5 s old near tissue."""
        o, u, end = self._line()
        floor = HalfSpace(-_Z, -float(cast(np.ndarray, self.core.p)[2]))
        if self.held:
            return MotionTarget.hold(
                self.hold_p.copy(), self.core.p_rcm, direction=-self.start_line[1], depth_limit=floor
            )
        return MotionTarget.along_line(
            MotionMode.RETRACT, o, u, float((end - o) @ u), self.core.p_rcm, depth_limit=floor
        )

    def _line_done(self) -> bool:
        """The current line is done: the tip stands still at its end or past it."""
        core, nav = self.core, self.core.s.navigation
        o, u, end = self._line()
        p = cast(np.ndarray, core.p)
        past = float((p - o) @ u) >= float((end - o) @ u) - nav.reach_tol_m  # the end moves with an overshoot
        return (
            past
            and float(np.linalg.norm(p - end)) <= nav.reach_tol_m + RECOVER_OVERSHOOT_M
            and (core.history.speed() <= nav.settle_speed_m_s)
        )

    def _hold(self) -> None:
        """The motion ended: hold where the tip is (not where the line ended: settling back there after an
        overshoot would be deeper)."""
        self.held, self.held_t = True, self.core.t
        self.hold_p = cast(np.ndarray, self.core.p).copy()

    def _line(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The current line: origin, unit direction and end (the back-off's, then the retrace's, which starts
        where the back-off ended)."""
        if self.retrace_end is None:
            o, u = self.start_line
            length = self.core.s.navigation.recover_backoff_m
        else:
            o, length = self.retrace_end - self.retrace, float(np.linalg.norm(self.retrace))
            u = self.retrace / length
        # A tip that overshot the end (the line rises) stays where it is, up to this far: settling back is deeper.
        progress = float((cast(np.ndarray, self.core.p) - o) @ u)
        return o, u, o + float(np.clip(progress, length, length + RECOVER_OVERSHOOT_M)) * u

    def _retrace_end(self, lost: np.ndarray, backed: np.ndarray) -> np.ndarray | None:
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
        self.retrace = to - backed
        return to
