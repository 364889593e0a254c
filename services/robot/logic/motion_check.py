"""Trust only microscope detections that the robot's own motion can explain.

A false detection (the optic disc's rim, a glare on a vessel, a shadow) may come with a confidence
above the trust threshold; taken into the Broyden update it corrupts the image Jacobian, and taken
as the tip it sends the servo away.  The needle is held by the robot, so between two frames its
image can only move as far as the robot moved it (times the image scale), plus the network's error
and the eye's slow drift.  ``MotionCheck`` keeps the last accepted detection with the robot's tip
position at its capture and refuses a new one that jumped further than that bound
(``MotionCheckSettings``).  The bound uses only the largest image scale, never the Jacobian's
direction, so it holds for any camera rotation or a mirrored image, and before the Jacobian has
learned anything.  A needle that really is somewhere else (the microscope moved, the reference was
itself false) shows up as a run of rejected detections that agree with each other: after
``reacquire_frames`` of them the newest becomes the reference.  Detections that stood still in the image
while the robot moved the needle (``run_motion_ratio``: a glare or the optic disc's rim does not move with
the robot; judged on the magnitude of the motion alone, so again for any camera rotation or mirroring) are
no needle, whether a run of refused ones or the reference and the newest (the reference is then forgotten,
and the next detection elsewhere becomes it).  Such a spot is remembered for ``static_memory_s``: a
detection there is refused, even once the robot stands still, unless the needle was tracked onto it.

Plain Python and numpy; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.robot.logic.settings import MotionCheckSettings
from shared import zoom


@dataclass(frozen=True)
class _Seen:
    tip_px: np.ndarray
    p_m: np.ndarray  # robot tip position at capture
    t: float  # capture time


class MotionCheck:
    def __init__(self, settings: MotionCheckSettings | None = None) -> None:
        self.s = settings or MotionCheckSettings()
        self.zoom = 1.0  # reported magnification relative to nominal (1 when not reported)
        self.rejected = 0
        self.reacquired = 0
        self.reset()

    def reset(self) -> None:
        """Forget the reference (a new trial, or the needle lost for long)."""
        self._ref: _Seen | None = None
        self._run: list[_Seen] = []
        self._static: list[_Seen] = []  # spots a run stood still at while the robot moved

    def set_zoom(self, magnification: float, r: float, centre_px: np.ndarray) -> None:
        """The image zoomed by ``r`` about ``centre_px``: the reference moves with it."""
        self.zoom = magnification if zoom.known(magnification) else self.zoom
        if self._ref is not None:
            self._ref = _Seen(zoom.rescale(self._ref.tip_px, r, centre_px), self._ref.p_m, self._ref.t)
        self._run = [_Seen(zoom.rescale(x.tip_px, r, centre_px), x.p_m, x.t) for x in self._run]
        self._static = [_Seen(zoom.rescale(x.tip_px, r, centre_px), x.p_m, x.t) for x in self._static]

    def bound_px(self, a: _Seen, p_m: np.ndarray, t: float, jacobian: np.ndarray | None) -> float:
        s = self.s
        scale = s.nominal_px_per_m * self.zoom
        if jacobian is not None and np.all(np.isfinite(jacobian)):
            scale = max(scale, float(np.linalg.norm(jacobian, 2)))
        moved = float(np.linalg.norm((np.asarray(p_m, float) - a.p_m)[:2]))
        return s.floor_px + s.motion_factor * scale * moved + s.drift_px_s * max(0.0, t - a.t)

    def check(self, tip_px: np.ndarray, p_m: np.ndarray, t: float, jacobian: np.ndarray | None = None) -> str | None:
        """Why the detection at ``tip_px`` (captured at ``t`` with the robot's tip at ``p_m``) contradicts the
        robot's motion, or None (it becomes the reference)."""
        seen = _Seen(np.asarray(tip_px, float).copy(), np.asarray(p_m, float).copy(), float(t))
        if not self.s.enabled:
            self._accept(seen)
            return None
        self._static = [x for x in self._static if seen.t - x.t <= self.s.static_memory_s]
        # A spot that stood still while the robot moved is no needle, unless the needle was tracked onto it.
        if self._at_static(seen) and (self._ref is None or not self._at_static(self._ref)):
            self.rejected += 1
            self._run = []
            return "microscope tip at a spot that stood still while the robot moved the needle"
        if self._ref is None:
            self._accept(seen)
            return None
        jump = float(np.linalg.norm(seen.tip_px - self._ref.tip_px))
        still = self._run_stood_still([self._ref, seen])
        if still is not None:  # the reference itself was such a spot: forget it
            self._static.append(seen)
            self._ref, self._run = None, []
            self.rejected += 1
            return still
        if self._run:
            last = self._run[-1]
            if float(np.linalg.norm(seen.tip_px - last.tip_px)) > self.bound_px(last, seen.p_m, seen.t, jacobian):
                self._run = []
        # Judged before the bound, which grows with the robot's motion and the time since the reference: a spot
        # that stood still while the robot moved is no needle even once the bound reaches it.
        still = self._run_stood_still([*self._run, seen]) if self._run else None
        if still is not None:
            self._static.append(seen)
            self._run = []
            self.rejected += 1
            return still
        bound = self.bound_px(self._ref, seen.p_m, seen.t, jacobian)
        if jump <= bound:
            self._accept(seen)
            return None
        self._run.append(seen)
        if len(self._run) >= self.s.reacquire_frames:
            self.reacquired += 1
            self._accept(seen)
            return None
        self.rejected += 1
        return f"microscope tip jumped {jump:.0f} px where the robot's motion explains at most {bound:.0f} px"

    def _at_static(self, seen: _Seen) -> bool:
        return any(float(np.linalg.norm(seen.tip_px - x.tip_px)) <= self.s.floor_px for x in self._static)

    def _run_stood_still(self, run: list[_Seen]) -> str | None:
        """Why detections that agree (a run of refused ones, or the reference and a new one) are not the needle:
        they barely moved while the robot moved it."""
        s, first, last = self.s, run[0], run[-1]
        expected = s.nominal_px_per_m * self.zoom * float(np.linalg.norm((last.p_m - first.p_m)[:2]))
        seen = float(np.linalg.norm(last.tip_px - first.tip_px))
        if expected > s.run_motion_min_px and seen < s.run_motion_ratio * expected:
            return f"microscope tip stood still ({seen:.0f} px) while the robot moved the needle ~{expected:.0f} px"
        return None

    def _accept(self, seen: _Seen) -> None:
        self._ref = seen
        self._run = []
