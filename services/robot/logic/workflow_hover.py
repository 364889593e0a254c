"""Hovering while the operator picks the subretinal goal: the tip follows the moving retina.

Navigation ends ``hover_m`` above the ILM, and the B-scan goal is clicked from there; breathing and the
ocular pulse move the retina tens of micrometres meanwhile.  ``HoverTracker`` keeps the tip
``hover_m`` above the ILM as it is predicted now: each trusted B-scan gives the ILM's height at its
capture (the tip's height then, less the tip-to-ILM distance), ``RetinaMotion`` the rise since, and the
hover target moves along Z by at most ``lower_step_m`` per B-scan.  The MPC moves there under a depth
floor halfway between the hover height and the ILM, and every step passes the supervisor; a supervisor
stop while waiting ends the tracking, and the tip holds where it is until the next phase.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from services.robot.logic.types import HalfSpace, MotionMode, MotionTarget
from services.robot.logic.workflow_core import WorkflowCore
from services.robot.logic.workflow_trust import PerceptionTrust

_Z = np.array([0.0, 0.0, 1.0])


class HoverTracker:
    def __init__(self, core: WorkflowCore, trust: PerceptionTrust) -> None:
        self.core = core
        self.trust = trust
        self.p: np.ndarray | None = None  # the hover target (None: not tracking)
        self.ilm_z: float | None = None  # the ILM's height under the tip now, as last predicted
        self.stopped = False

    def reset(self) -> None:
        self.p, self.ilm_z, self.stopped = None, None, False

    def stop(self) -> None:
        """A supervisor stop: hold from now on."""
        self.p, self.stopped = None, True

    def step(self, new_bscan: bool) -> None:
        core, nav, trust = self.core, self.core.s.navigation, self.trust
        if not nav.hover_track or self.stopped:
            return
        if self.p is None:
            self.p = cast(np.ndarray, core.hold_p).copy()
        b = trust.bscan
        if not new_bscan or b is None:
            return
        to_ilm = b.tip_to_ilm_m()
        p_cap = core.history.at(b.capture_t)
        if to_ilm is None or p_cap is None:
            return
        rise = trust.retina.rise(b.capture_t, core.t)
        self.ilm_z = float(p_cap[2]) - to_ilm + (0.0 if rise is None else rise)
        dz = self.ilm_z + nav.hover_m - float(self.p[2])
        if abs(dz) > nav.hover_track_tol_m:
            self.p[2] += float(np.clip(dz, -nav.lower_step_m, nav.lower_step_m))

    def target(self) -> MotionTarget | None:
        """Where the tip hovers now (None: hold still, also once it is there)."""
        core = self.core
        if self.p is None or self.ilm_z is None or core.p is None:
            return None
        if float(np.linalg.norm(self.p - core.p)) <= core.s.navigation.hover_track_tol_m:
            return None
        floor = self.ilm_z + 0.5 * self.core.s.navigation.hover_m
        return MotionTarget(MotionMode.MOVE, self.p.copy(), self.core.p_rcm, depth_limit=HalfSpace(-_Z, -floor))
