"""Which perception the workflow acts on, and when it holds or pauses for a late one.

A perception is *trusted* when the network found the tip with a confidence of at least
``min_confidence`` (``shared.trust``).  The newest trusted microscope detection and B-scan drive the
workflow; the newest of any kind only explains a pause.  An untrusted frame is no new information:
the workflow pauses only once nothing trusted arrived within the staleness limit, so one
low-confidence frame among good ones does not stop a procedure.

Ages are judged on the control clock from receipt and the estimated capture latency
(``supervisor.data_age``).  Two windows per stream:

* *problems* (``detection_problem``, ``bscan_problem``): the reason to pause and ask the operator,
  or to refuse a start or resume (``strict``: the newest perception itself must be trusted);
* *holds* (``detection_hold``, ``bscan_hold``): a perception a little late is no reason to ask the
  operator yet; the motion stands still where it is, before the supervisor's staleness limits would
  stop it, until a fresh one arrives or it is ``late_pause_s`` old.

A microscope detection that jumped further than the robot's own motion explains
(``motion_check.MotionCheck``) is not trusted either, so it never reaches the servo or its Broyden update.

Far from the retina (the trusted B-scan's ILM clearance, carried forward by the robot's own motion
since its capture, is at least ``far_clearance_m``) a B-scan stays good for longer: the scan plane
lags a fast lateral move.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import numpy as np

from services.robot.logic.motion_check import MotionCheck
from services.robot.logic.retina_motion import RetinaMotion
from services.robot.logic.supervisor import data_age
from services.robot.logic.types import BScanPerception, MicroscopeDetection
from services.robot.logic.workflow_core import WorkflowCore

Perception = MicroscopeDetection | BScanPerception


class PerceptionTrust:
    """The newest trusted and the newest received perception per stream, and their age windows."""

    def __init__(self, core: WorkflowCore) -> None:
        self.core = core
        self.det: MicroscopeDetection | None = None  # newest trusted
        self.bscan: BScanPerception | None = None
        self.det_latest: MicroscopeDetection | None = None  # newest of any kind
        self.bscan_latest: BScanPerception | None = None
        # Newest trusted B-scan with the RPE under the tip: what the supervisor judges a deeper step in
        # tissue by (``Supervisor._depth_guard``), so holds and pauses while inserting are timed on it.
        self.bscan_depth: BScanPerception | None = None
        self._far_when_held = False  # the trusted B-scan was far from tissue when the current hold began
        self.motion = MotionCheck(core.s.motion_check)
        self.jacobian: Callable[[], np.ndarray] | None = None  # the servo's image Jacobian, for the motion check
        self._jumped: tuple[MicroscopeDetection, str] | None = None  # the newest detection the check refused
        self.retina = RetinaMotion()  # the retina's height ahead of the tip, from the trusted B-scans
        # The ILM's height under the tip in the robot's frame, from the newest trusted B-scan that showed it,
        # and that B-scan's capture time: how high above the retina the tip is, however long it held still.
        self.ilm_z: tuple[float, float] | None = None

    def take(self, detection: MicroscopeDetection | None, bscan: BScanPerception | None) -> tuple[bool, bool]:
        """Take this cycle's new perceptions (``None``: nothing new); whether each brought a trusted one."""
        new_det = detection is not None
        new_bscan = bscan is not None
        if detection is not None:
            self.det_latest = detection
            new_det = self.untrusted(detection, "microscope view") is None
            if new_det:
                why = self._contradicts_motion(detection)
                if why is not None:
                    self._jumped = (detection, why)
                    self.core.count("detection_refused")
                    new_det = False
            if new_det:
                self.det = detection
        if bscan is not None:
            self.bscan_latest = bscan
            new_bscan = self.untrusted(bscan, "B-scan") is None
            if new_bscan:
                self.bscan = bscan
                if bscan.tip_to_rpe_m() is not None:
                    self.bscan_depth = bscan
                self._observe_retina(bscan)
                to_ilm = bscan.tip_to_ilm_m()
                if to_ilm is not None and self.core.history.covers(bscan.capture_t):  # else the pose is not known
                    p_cap = cast(np.ndarray, self.core.history.at(bscan.capture_t))
                    self.ilm_z = (float(p_cap[2]) - to_ilm, bscan.capture_t)
        return new_det, new_bscan

    def _along(self, p: np.ndarray) -> float:
        """Position ``p`` along the needle's axis seen from above (the B-scan's lateral direction)."""
        d = self.core.d
        n = 0.0 if d is None else float(np.hypot(d[0], d[1]))
        return 0.0 if d is None or n < 1e-9 else float(p[:2] @ d[:2]) / n

    def _observe_retina(self, b: BScanPerception) -> None:
        p = self.core.history.at(b.capture_t)
        if p is not None:
            self.retina.observe(b, self._along(p))

    def rpe_clearance_now(self) -> float | None:
        """The tip's height above the RPE now: the trusted B-scan's, carried forward by the robot's motion
        since, and lower still by how far the retina rose since that B-scan's capture (predicted over the
        pipeline's latency)."""
        b, core = self.bscan_depth, self.core
        carried = self.carried_forward(b, b.tip_to_rpe_m() if b is not None else None)
        if carried is None or b is None or core.p is None:
            return carried
        moved = self._along(core.p) - self._along(cast(np.ndarray, core.history.at(b.capture_t)))  # carried: covered
        rise = self.retina.rise(b.capture_t, core.t, moved)
        return carried if rise is None else carried - max(0.0, rise)

    def _contradicts_motion(self, det: MicroscopeDetection) -> str | None:
        p = self.core.history.at(det.capture_t)
        if p is None or det.tip_px is None:
            return None
        J = self.jacobian() if self.jacobian is not None else None
        return self.motion.check(np.asarray(det.tip_px, float), p, det.capture_t, J)

    def untrusted(self, p: Perception, view: str) -> str | None:
        """Why a perception is not trusted, or None."""
        if self._jumped is not None and p is self._jumped[0]:
            return self._jumped[1]
        min_confidence = self.core.s.perception.min_confidence
        if p.tip_px is None:
            return f"needle not detected in the {view}"
        if p.confidence < min_confidence:
            kind = "microscope detection" if view == "microscope view" else "B-scan detection"
            return f"{kind} confidence {p.confidence:.2f} < {min_confidence:.2f}"
        return None

    def _age(self, p: Perception) -> float:
        return data_age(self.core.t, p.received_t, p.latency_s)

    def perception_problem(
        self,
        trusted: Perception | None,
        latest: Perception | None,
        view: str,
        what: str,
        stale_s: float,
        untrusted_span_s: float | None = None,
    ) -> str | None:
        """``stale_s`` bounds the trusted perception's age (since capture); ``untrusted_span_s``, when given,
        also bounds the capture-time span of newer, untrusted ones (a run of missed frames)."""
        if latest is None:
            return f"no {what} received"
        if trusted is None:
            return self.untrusted(latest, view)
        age = self._age(trusted)
        if age > stale_s:
            if trusted is latest:
                return f"{what} is {age * 1e3:.0f} ms old"
            return f"{self.untrusted(latest, view)} (nothing trusted for {age * 1e3:.0f} ms)"
        if untrusted_span_s is not None and latest is not trusted:
            span = latest.capture_t - trusted.capture_t
            if span > untrusted_span_s:
                return f"{self.untrusted(latest, view)} (nothing trusted in {span * 1e3:.0f} ms of B-scans)"
        return None

    def detection_problem(self, strict: bool = False) -> str | None:
        """``strict`` (starting or resuming): the newest detection itself must be trusted."""
        ps = self.core.s.perception
        problem = self.perception_problem(
            self.det, self.det_latest, "microscope view", "microscope detection", ps.detection_stale_s
        )
        if problem is None and strict and self.det_latest is not None:
            problem = self.untrusted(self.det_latest, "microscope view")
        return problem

    def tip_unseen(self) -> bool:
        """Fresh microscope detections arrive, and the newest sees the needle's base confidently but not its tip."""
        latest, ps = self.det_latest, self.core.s.perception
        return (
            latest is not None
            and self._age(latest) <= ps.detection_stale_s
            and (latest.tip_px is None or latest.confidence < ps.min_confidence)
            and latest.base_confidence >= ps.min_confidence
        )

    def carried_forward(self, b: BScanPerception | None, to_layer_m: float | None) -> float | None:
        """A tip-to-layer depth from B-scan ``b``, less how far the tip has moved down since its capture."""
        core = self.core
        if b is None or to_layer_m is None or core.p is None or not core.history.covers(b.capture_t):
            return None
        return to_layer_m - float(cast(np.ndarray, core.history.at(b.capture_t))[2] - core.p[2])  # covered: not None

    def ilm_clearance(self, max_age_s: float) -> float | None:
        """The tip's height above the ILM by the newest trusted B-scan that showed it (the retina taken as still
        since), if that B-scan is at most ``max_age_s`` old."""
        core = self.core
        if self.ilm_z is None or core.p is None or core.t - self.ilm_z[1] > max_age_s:
            return None
        return float(core.p[2]) - self.ilm_z[0]

    def far_from_tissue(self, b: BScanPerception | None) -> bool:
        """The trusted B-scan ``b``'s ILM clearance, carried forward by the motion since, is still large."""
        clearance = self.carried_forward(b, b.tip_to_ilm_m() if b is not None else None)
        return clearance is not None and clearance >= self.core.s.perception.far_clearance_m

    def bscan_problem(self, need_ilm: bool = True, strict: bool = False, inserting: bool = False) -> str | None:
        """``strict`` (starting or resuming an insertion or a descent): the newest B-scan itself must be
        trusted.  ``inserting``: the trusted B-scan may be ``bscan_stale_s`` old, but B-scans that missed
        the needle may span at most ``insert_stale_s`` after it.  Otherwise, far from the retina, a trusted
        B-scan stays good for ``bscan_far_stale_s``."""
        ps = self.core.s.perception
        stale_s, span_s = ps.bscan_stale_s, (ps.insert_stale_s if inserting else None)
        if not inserting and not strict and self.far_from_tissue(self.bscan):
            stale_s = max(stale_s, ps.bscan_far_stale_s)
        problem = self.perception_problem(self.bscan, self.bscan_latest, "B-scan", "B-scan perception", stale_s, span_s)
        if problem is None and strict and self.bscan_latest is not None:
            problem = self.untrusted(self.bscan_latest, "B-scan")
        if problem is None and need_ilm and self.bscan is not None and self.bscan.tip_to_ilm_m() is None:
            return "no ILM segmentation below the needle tip"
        if problem is None and inserting and self.bscan is not None and self.bscan_depth is not self.bscan:
            # As long as ``bscan_hold`` holds for it: while the newest B-scan is the trusted one.
            age = math.inf if self.bscan_depth is None else self._age(self.bscan_depth)
            if age > (ps.late_pause_s if self.bscan_latest is self.bscan else ps.bscan_stale_s):
                return f"no RPE segmentation under the needle tip for {age * 1e3:.0f} ms"
        return problem

    def hold_reason(self, trusted: Perception | None, what: str, start_s: float, end_s: float) -> str | None:
        """Hold still while the trusted perception's age lies in (``start_s``, ``end_s``]."""
        if trusted is None:
            return None
        age = self._age(trusted)
        if start_s < age <= end_s:
            return f"holding for a fresh {what} (the last is {age * 1e3:.0f} ms old)"
        return None

    def detection_hold(self) -> str | None:
        """Why to hold still for a microscope detection: the newest one is trusted (nothing newer came at all,
        so the pipeline is slow rather than the needle lost) and between ``hold_late_s`` and ``late_pause_s`` old."""
        if self.det_latest is not self.det:
            return None
        ps = self.core.s.perception
        return self.hold_reason(self.det, "microscope detection", ps.hold_late_s, ps.late_pause_s)

    def bscan_hold(self, inserting: bool = False, moving_since: float = -math.inf) -> str | None:
        """Why to hold still for a B-scan: before the supervisor's staleness limit would stop a deeper step.

        The trusted B-scan is older than ``hold_late_s`` (``far_hold_s`` far from tissue) but not yet
        ``late_pause_s`` old, when the workflow pauses (``far_search_s`` for a needle that was far from tissue
        when it began holding still: it has not moved since).  That holds whether nothing newer came at all (a
        slow pipeline) or newer B-scans lost the needle: standing still is as safe as a pause and lets the
        plane catch up with the needle.  While inserting, B-scans that lost the needle pause sooner
        (``insert_stale_s`` of them, or a trusted one ``bscan_stale_s`` old), and the hold is timed on the
        newest B-scan with the RPE under the tip (``bscan_depth``), as the supervisor's depth guard is: a
        trusted B-scan whose layers are unsegmented around the tip licenses no deeper step.  Navigating, within
        ``late_pause_s`` of ``moving_since`` (when the motion started or resumed, on an older B-scan, or
        before any B-scan showed the needle) the hold lasts until a B-scan shows the needle."""
        b = self.bscan
        ps = self.core.s.perception
        if b is None:
            # No B-scan has shown the needle yet: the supervisor would stop any deeper step (aligning moves
            # are not all level), so the needle stands still while the scan plane looks for it.
            if not inserting and self.core.t - moving_since <= ps.late_pause_s:
                return "holding for a B-scan that shows the needle"
            return None
        far = not inserting and self.far_from_tissue(b)
        holding = self.core.waiting is not None
        if not holding:
            self._far_when_held = far
        elif self._far_when_held and not inserting:
            far = True  # held still since it was judged far: the clearance has not shrunk by the robot's motion
        end = max(ps.late_pause_s, ps.bscan_far_stale_s) if far else ps.late_pause_s
        if holding and far:
            end = max(end, ps.far_search_s)
        what = "B-scan perception"
        if self.bscan_latest is not b:
            what = "B-scan that shows the needle"
            if inserting:
                end = ps.bscan_stale_s
        if not inserting and self.core.t - moving_since <= ps.late_pause_s:
            end = math.inf  # just started or resumed on an older B-scan: the plane gets late_pause_s to show it
        if inserting and self.bscan_depth is not b:
            b, what = self.bscan_depth, "B-scan that shows the RPE under the needle tip"
        return self.hold_reason(b, what, ps.far_hold_s if far else ps.hold_late_s, end)
