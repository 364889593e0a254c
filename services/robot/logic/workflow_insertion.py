"""Insertion along the needle axis to the subretinal goal, and retraction back out.

``insert``   from where the tip is at ``start``, along the needle's own axis by the tip-goal distance
             measured in the B-scan (MPC insertion mode); the goal is reached once the tip has settled
             at the line's end point, and the workflow holds for the injection.  The MPC's depth limit
             sits just past that end point.
``retract``  back along the axis: past the insertion start point by ``retract_clearance_m`` (at least
             ``min_retract_m``), or, when nothing was inserted, ``min_retract_m`` along the needle or less,
             as far as the tip then stands ``min_retract_m`` above the ILM (nothing, from high above it:
             rising further would take the needle out of the OCT's depth range for the next trial).

While inserting, B-scans that miss the needle are tolerated for ``insert_stale_s`` and a late one
makes the motion hold (perception trust).  Breathing lifts the retina under an inserting needle:
while the tip, by the latest trusted B-scan carried forward by the motion since, is within
``rpe_hold_m`` of the RPE, the insertion holds still, before the supervisor's depth guard would stop
it, and goes on once the tip is ``rpe_hold_hysteresis_m`` further away; held longer than
``rpe_hold_max_s``, it pauses for the operator.  The clearance is judged where the retina is now:
the trusted B-scan's, carried forward by the motion since, or lower if the retina has been rising
(``RetinaMotion``: measured ahead of the tip, beyond its dimple, and predicted over the pipeline's
latency).  When the tissue comes up closer than ``rpe_backoff_m`` onto the needle, during the insertion or while it holds for the injection, the
needle backs off along its own axis until the tip is ``rpe_hold_m + rpe_hold_hysteresis_m`` above the
RPE again, and once the retina moves back it goes on to the goal: the insertion from there, and a needle
holding for the injection back to the insertion's end point (the goal is where the operator clicked, not
where breathing pushed the needle), no closer to the RPE than ``rpe_hold_m``.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from services.robot.logic.types import HalfSpace, MotionMode, MotionTarget
from services.robot.logic.workflow_core import TaskState, WorkflowCore
from services.robot.logic.workflow_trust import PerceptionTrust


class Insertion:
    """The B-scan goal, the insertion line and the retraction line."""

    def __init__(self, core: WorkflowCore, trust: PerceptionTrust) -> None:
        self.core = core
        self.trust = trust
        self.new_trial()

    def new_trial(self) -> None:
        self.bscan_goal: np.ndarray | None = None  # (column, row) in the B-scan
        self.distance_m: float | None = None  # how far to insert along the axis
        self.line_o: np.ndarray | None = None  # insertion start point and direction
        self.line_u: np.ndarray | None = None
        self.retract_o: np.ndarray | None = None
        self.retract_u: np.ndarray | None = None
        self.retract_dist = 0.0
        self.inserted = False  # the needle went in along the insertion line and is not yet retracted
        self.backoff_to: float | None = None  # while backing off: the distance along the line to back off to
        self.returning = False  # holding for the injection: going back to the goal after a back-off

    def set_goal(self, col: float, row: float, distance_m: float) -> None:
        self.bscan_goal = np.array([col, row])
        self.distance_m = distance_m

    def begin(self) -> None:
        """Start inserting from where the tip is now, along the needle's current direction."""
        self.line_o, self.line_u = cast(np.ndarray, self.core.p).copy(), cast(np.ndarray, self.core.d).copy()
        self.inserted = True

    def _end(self) -> np.ndarray:
        # Called once the goal is set and the insertion began (``set_goal``, ``begin``).
        return cast(np.ndarray, self.line_o) + cast(float, self.distance_m) * cast(np.ndarray, self.line_u)

    # ---- the cycle ---------------------------------------------------------------------------

    def step(self) -> None:
        """One insertion cycle: hold, pause, or arrive at the goal and hold for the injection."""
        core, trust = self.core, self.trust
        late = trust.bscan_hold(inserting=True)
        rpe = self._rpe_hold()
        self._plan_backoff(None if late is not None else self._rpe_clearance())
        hold = late or rpe
        if (
            hold is not None
            and core.rpe_hold_since is not None
            and core.t - core.rpe_hold_since > core.s.insertion.rpe_hold_max_s
        ):
            core.pause(f"insertion paused: {hold} for {core.t - core.rpe_hold_since:.1f} s")
            return
        if self.backoff_to is not None:  # moving back along the axis, not holding
            core.waiting = None
            return
        if core.hold_for_late(hold):
            return
        problem = trust.bscan_problem(need_ilm=False, inserting=True)
        if problem is not None:
            core.pause(f"insertion paused: {problem}")
        elif core.settled_at(self._end()):
            core.go(TaskState.INJECT, "subretinal goal reached; holding for injection")
            core.event("volume_request", "volume scan for the insertion error")

    def _rpe_clearance(self) -> float | None:
        """The tip's height above the RPE now, from a fresh trusted B-scan (None: none to judge by)."""
        if self.trust.bscan_problem(need_ilm=False, inserting=True) is not None:
            return None
        return self.trust.rpe_clearance_now()

    def _plan_backoff(self, to_rpe_now: float | None) -> None:
        """Back off along the axis when the tissue came closer than ``rpe_backoff_m`` (and until the tip is
        ``rpe_hold_m + rpe_hold_hysteresis_m`` above the RPE); stop backing off once it is."""
        core, ins = self.core, self.core.s.insertion
        if self.line_o is None or to_rpe_now is None:
            return
        u = cast(np.ndarray, self.line_u)
        progress = float((cast(np.ndarray, core.p) - self.line_o) @ u)
        want = ins.rpe_hold_m + ins.rpe_hold_hysteresis_m
        if to_rpe_now >= want:
            if self.backoff_to is not None and core.state is TaskState.INJECT:
                self.returning = True
                core.message = "the tissue moved back; returning to the subretinal goal"
            self.backoff_to = None
            return
        if self.backoff_to is None and to_rpe_now >= ins.rpe_backoff_m:
            return
        rise_per_m = max(abs(float(u[2])), 0.2)  # backing off by s raises the tip by s |u_z|
        # Behind the insertion start if need be (the tissue rose before the needle went in), never further
        # back than a retraction would go.
        target = max(-ins.retract_clearance_m, progress - (want - to_rpe_now) / rise_per_m)
        if self.backoff_to is None:
            core.count("tissue_backoff")
            core.message = f"backing off along the axis: the tissue came up to {to_rpe_now * 1e6:.0f} µm above the RPE"
            core.event("backoff", core.message, to_rpe_m=to_rpe_now)
            self.backoff_to = target
            self.returning = False
        else:
            self.backoff_to = min(self.backoff_to, target)

    def _rpe_hold(self) -> str | None:
        """Why to hold the insertion for the retina to move back: the tip is within ``rpe_hold_m`` of the
        RPE in the latest trusted B-scan (fresh, and carried forward by the motion since, or where the rising
        retina is predicted now), short of the end."""
        core, trust, ins = self.core, self.trust, self.core.s.insertion
        to_rpe_now = trust.rpe_clearance_now()
        if (
            to_rpe_now is None
            or trust.bscan_problem(need_ilm=False, inserting=True) is not None
            or core.settled_at(self._end())
        ):
            core.rpe_hold_since = None
            return None
        band = ins.rpe_hold_m + (ins.rpe_hold_hysteresis_m if core.rpe_hold_since is not None else 0.0)
        if to_rpe_now >= band:
            core.rpe_hold_since = None
            return None
        if core.rpe_hold_since is None:
            core.rpe_hold_since = core.t
        return f"holding: the tip is {to_rpe_now * 1e6:.0f} µm above the RPE (the retina came up)"

    def inject_step(self) -> None:
        """Holding for the injection: back off along the axis if the tissue rises onto the still needle, and
        go back to the goal once it moved back, deeper on a fresh trusted B-scan only (as the insertion)."""
        core, trust = self.core, self.trust
        self._plan_backoff(self._rpe_clearance())
        if self.backoff_to is not None or not self.returning:
            core.waiting = None
            return
        if core.hold_for_late(trust.bscan_hold(inserting=True) or trust.bscan_problem(need_ilm=False, inserting=True)):
            return
        if core.settled_at(self._end()):
            self.returning = False
            core.hold_p = cast(np.ndarray, core.p).copy()
            core.message = "back at the subretinal goal; holding for injection"
            # A volume acquired while the needle backed off shows it short of the goal: scan again.
            core.event("volume_request", "volume scan for the insertion error (back at the goal)")

    def plan_retract(self) -> float:
        """Set the retraction line from where the tip is now; how far it retracts."""
        core, ins = self.core, self.core.s.insertion
        if self.line_o is not None and self.inserted:
            u = cast(np.ndarray, self.line_u)  # set with line_o
            inserted = max(0.0, float((core.p - self.line_o) @ u))
            dist = max(inserted + ins.retract_clearance_m, ins.min_retract_m)
        else:
            u = cast(np.ndarray, core.d).copy()
            dist = ins.min_retract_m
            clearance = self.trust.ilm_clearance(ins.retract_ilm_age_s)
            rise = -float(u[2])  # the tip's rise per metre back along the axis
            if clearance is not None and rise > 1e-3:
                dist = min(dist, max(0.0, ins.min_retract_m - clearance) / rise)
        self.retract_o, self.retract_u, self.retract_dist = cast(np.ndarray, core.p).copy(), -u, dist
        self.backoff_to, self.returning = None, False
        return dist

    def retract_step(self) -> None:
        # Retracting: plan_retract set the line.
        if self.core.settled_at(
            cast(np.ndarray, self.retract_o) + self.retract_dist * cast(np.ndarray, self.retract_u)
        ):
            self.inserted = False
            self.core.go(TaskState.DONE, "retracted; trial done")

    # ---- outputs -----------------------------------------------------------------------------

    def depth_limit(self) -> HalfSpace | None:
        """Along the insertion line: just past its end point, and no further than where the tip would be
        ``rpe_hold_m`` above the RPE (predicted now), so the MPC slows down before the tissue rather than the
        supervisor's look-ahead stopping it."""
        if self.line_o is None:
            return None
        ins = self.core.s.insertion
        line_u = cast(np.ndarray, self.line_u)  # set with line_o, as the distance is
        reach = cast(float, self.distance_m) + ins.reach_tol_m
        to_rpe = self._rpe_clearance() if self.core.p is not None else None
        if to_rpe is not None:
            progress = float((cast(np.ndarray, self.core.p) - self.line_o) @ line_u)
            room = max(0.0, (to_rpe - ins.rpe_hold_m) / max(abs(float(line_u[2])), 0.2))
            reach = min(reach, progress + room)
        return HalfSpace(line_u.copy(), float(line_u @ self.line_o) + reach)

    def remaining(self) -> float | None:
        """Remaining insertion distance along the axis."""
        if self.line_o is None:
            return None
        return float(self.distance_m - (self.core.p - self.line_o) @ self.line_u)

    def insert_target(self) -> MotionTarget:
        line_o, line_u = cast(np.ndarray, self.line_o), cast(np.ndarray, self.line_u)
        if self.backoff_to is None:
            dist, limit = cast(float, self.distance_m), self.depth_limit()
        else:
            # Backing off only ever goes back: a tip that overshot the back-off point stays where it is, and no
            # plan goes deeper than the tip is now (the back-off runs on B-scans of any age, and the supervisor
            # stops any deeper motion on one over 0.5 s old near the RPE).
            progress = float((cast(np.ndarray, self.core.p) - line_o) @ line_u)
            dist = min(self.backoff_to, progress)
            limit = HalfSpace(line_u.copy(), float(line_u @ line_o) + progress)
        return MotionTarget.along_line(MotionMode.INSERT, line_o, line_u, dist, self.core.p_rcm, limit)

    def moves_while_injecting(self) -> bool:
        """Holding for the injection, the needle moves along its axis: backing off, or back to the goal."""
        return self.backoff_to is not None or self.returning

    def retract_target(self) -> MotionTarget:
        return MotionTarget.along_line(
            MotionMode.RETRACT,
            cast(np.ndarray, self.retract_o),
            cast(np.ndarray, self.retract_u),
            self.retract_dist,
            self.core.p_rcm,
        )
