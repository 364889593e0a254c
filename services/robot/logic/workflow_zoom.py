"""The microscope's zoom, followed by the workflow when the camera reports it.

A zoom scales the image about (nearly) its centre, so the clicked microscope goal, a pixel, names
another retinal point afterwards, and the image Jacobian is off by the zoom ratio.  When a
detection's magnification differs from the last one, ``ZoomFollower`` rescales the image Jacobian
(``BroydenJacobian.rescale``) and the motion check's reference at once, and keeps the goal on its
retinal point by scaling it about the zoom centre the camera measured at that change
(``services/camera/zoom_centre.py``; the image centre until one was measured).  The goal is not carried relative to the tip: a zoom
estimated from the images (``services/camera/zoom_estimate.py``) is reported a few frames late, when
the detections before the report already show the new zoom.
"""

from __future__ import annotations

from services.robot.logic.types import MicroscopeDetection
from services.robot.logic.workflow_core import WorkflowCore
from services.robot.logic.workflow_navigation import Navigation
from services.robot.logic.workflow_trust import PerceptionTrust
from shared import zoom


class ZoomFollower:
    def __init__(self, core: WorkflowCore, trust: PerceptionTrust, nav: Navigation) -> None:
        self.core = core
        self.trust = trust
        self.nav = nav
        self.magnification: float | None = None  # the last reported zoom

    def follow(self, det: MicroscopeDetection) -> None:
        if not zoom.known(det.magnification):
            return
        if self.magnification is None:
            self.magnification = det.magnification
            self.trust.motion.set_zoom(det.magnification, 1.0, zoom.centre(det.zoom_centre_px, *det.image_size))
            return
        r = zoom.ratio(det.magnification, self.magnification)
        if r == 1.0:
            return
        self.magnification = det.magnification
        self.core.count("zoom_followed")
        centre = zoom.centre(det.zoom_centre_px, *det.image_size)
        goal = self.nav.goal_px
        if goal is not None:
            g = zoom.rescale(goal, r, centre)
            self.nav.set_goal(float(g[0]), float(g[1]))
        self.nav.servo.jacobian.rescale(r)
        self.trust.motion.set_zoom(det.magnification, r, centre)
        self.core.event(
            "zoom",
            f"microscope zoom x{r:.3f} (magnification {det.magnification:.3f}): goal and image Jacobian follow",
            ratio=r,
            goal_px=None if self.nav.goal_px is None else self.nav.goal_px.tolist(),
        )
