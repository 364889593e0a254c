"""The microscope's zoom, followed by the workflow when the camera reports it.

A zoom scales the image about (nearly) its centre, so the clicked microscope goal, a pixel, names
another retinal point afterwards, and the image Jacobian is off by the zoom ratio.  When a
detection's reported magnification differs from the last one, ``ZoomFollower`` rescales the image
Jacobian (``BroydenJacobian.rescale``) and the motion check's reference at once, and keeps the goal
on its retinal point.  The goal is carried relative to the tip, which is near it during navigation:
``goal' = tip' + r (goal - tip)``, with ``tip`` the last trusted detection moved by the robot's
motion since (through the Jacobian) and ``tip'`` the first detection at the new zoom, so the
principal point's offset from the image centre hardly matters; without a trusted pair it is
scaled about the image centre.  A zoom the camera does not report is absorbed by the Broyden
update and the motion check's reacquisition instead.
"""

from __future__ import annotations

import numpy as np

from services.robot.logic.types import MicroscopeDetection
from services.robot.logic.workflow_core import WorkflowCore
from services.robot.logic.workflow_navigation import Navigation
from services.robot.logic.workflow_trust import PerceptionTrust
from shared import zoom

#: The trusted detection before the zoom counts as an anchor for the goal only if this recent (s).
ANCHOR_MAX_AGE_S = 0.5


class ZoomFollower:
    def __init__(self, core: WorkflowCore, trust: PerceptionTrust, nav: Navigation) -> None:
        self.core = core
        self.trust = trust
        self.nav = nav
        self.magnification: float | None = None  # the last reported zoom
        self.changes = 0

    def follow(self, det: MicroscopeDetection) -> None:
        if not zoom.known(det.magnification):
            return
        if self.magnification is None:
            self.magnification = det.magnification
            self.trust.motion.set_zoom(det.magnification, 1.0, zoom.image_centre(*det.image_size))
            return
        r = zoom.ratio(det.magnification, self.magnification)
        if r == 1.0:
            return
        self.magnification = det.magnification
        self.changes += 1
        self.core.count("zoom_followed")
        centre = zoom.image_centre(*det.image_size)
        old_goal = self.nav.goal_px
        if old_goal is not None:
            goal = self._carried_goal(det, old_goal, r, centre)
            self.nav.set_goal(float(goal[0]), float(goal[1]))
        self.nav.servo.jacobian.rescale(r)
        self.trust.motion.set_zoom(det.magnification, r, centre)
        self.core.event(
            "zoom",
            f"microscope zoom x{r:.3f} (magnification {det.magnification:.3f}): goal and image Jacobian follow",
            ratio=r,
            goal_px=None if self.nav.goal_px is None else self.nav.goal_px.tolist(),
        )

    def _carried_goal(self, det: MicroscopeDetection, goal: np.ndarray, r: float, centre: np.ndarray) -> np.ndarray:
        core, before = self.core, self.trust.det
        ok = (
            before is not None
            and before.tip_px is not None
            and det.tip_px is not None
            and det.confidence >= core.s.perception.min_confidence
            and det.capture_t - before.capture_t <= ANCHOR_MAX_AGE_S
        )
        p_then = core.history.at(before.capture_t) if ok and before is not None else None
        p_now = core.history.at(det.capture_t) if ok else None
        if p_then is None or p_now is None or before is None or det.tip_px is None:
            return zoom.rescale(goal, r, centre)
        tip_then = np.asarray(before.tip_px, float) + self.nav.servo.jacobian.J @ (p_now - p_then)[:2]
        return np.asarray(det.tip_px, float) + r * (np.asarray(goal, float) - tip_then)
