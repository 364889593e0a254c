"""2D visual servoing with an image Jacobian estimated online by Broyden's update (paper, Sec. IV-D).

The image Jacobian ``J`` maps a change of the tool tip's XY position in the robot frame (m) to
the change of its pixel position in the microscope image.  It starts as any non-singular matrix
(identity by default) and is corrected by Broyden's rank-one update

    J <- J + beta (di - J dp) dp^T / (dp^T dp)

whenever the tip has moved more than ``update_min_px`` in the image *and* ``update_min_m`` in
the robot since the last update (the "anchor").  No other robot-camera calibration exists, so a
change of the microscope's position is absorbed by later updates, and so is a change of magnification
that the camera does not report (a reported one rescales ``J`` at once: ``rescale``).  Two
guards keep bad pairs out: the anchor is dropped when the robot moved along Z (that image
motion is not explained by XY), and when the image moved with the robot still (the microscope
moved, or a detection jumped).  Each new detection yields the XY waypoint

    p_desired = p_capture + gain * J^{-1} (goal_px - tip_px)   (step length at most max_step_m)

where ``p_capture`` is the robot's tip position when the image was captured.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.robot.logic.settings import ServoSettings


class BroydenJacobian:
    def __init__(self, settings: ServoSettings | None = None, J0: np.ndarray | None = None) -> None:
        self.s = settings or ServoSettings()
        self.reset(J0)

    def reset(self, J0: np.ndarray | None = None) -> None:
        J = np.asarray(self.s.j0_px_per_m if J0 is None else J0, dtype=float).reshape(2, 2)
        if abs(np.linalg.det(J)) < 1e-300:
            raise ValueError("the initial image Jacobian must be non-singular")
        self.J = J.copy()
        self.updates = 0
        self.refused = 0
        self._anchor_px: np.ndarray | None = None
        self._anchor_p: np.ndarray | None = None

    def update(self, di: np.ndarray, dp: np.ndarray) -> bool:
        """One Broyden step from an observed pair (pixel change, XY change in m)."""
        di = np.asarray(di, float)
        dp = np.asarray(dp, float)
        nn = float(dp @ dp)
        if nn <= 0.0:
            return False
        J_new = self.J + self.s.beta * np.outer(di - self.J @ dp, dp) / nn
        if not np.all(np.isfinite(J_new)) or np.linalg.cond(J_new) > self.s.max_condition:
            self.refused += 1
            return False
        self.J = J_new
        self.updates += 1
        return True

    def observe(self, tip_px: np.ndarray, tip_p: np.ndarray) -> bool:
        """Feed a (pixel, robot tip position at capture) pair; True if the Jacobian was updated."""
        tip_px = np.asarray(tip_px, float)
        tip_p = np.asarray(tip_p, float)
        if self._anchor_px is None or self._anchor_p is None:
            self._set_anchor(tip_px, tip_p)
            return False
        di = tip_px - self._anchor_px
        dp3 = tip_p - self._anchor_p
        dp = dp3[:2]
        ni, npos = float(np.linalg.norm(di)), float(np.linalg.norm(dp))
        if abs(dp3[2]) > self.s.update_min_m:
            self._set_anchor(tip_px, tip_p)
            return False
        if ni > self.s.update_min_px and npos < 0.25 * self.s.update_min_m:
            self._set_anchor(tip_px, tip_p)
            return False
        if ni > self.s.update_min_px and npos > self.s.update_min_m:
            updated = self.update(di, dp)
            self._set_anchor(tip_px, tip_p)
            return updated
        return False

    def rescale(self, r: float) -> None:
        """The image zoomed by ``r``: every pixel distance is ``r`` times longer; the anchor (at the old
        zoom) is dropped."""
        self.J = r * self.J
        self._anchor_px = self._anchor_p = None

    def _set_anchor(self, tip_px: np.ndarray, tip_p: np.ndarray) -> None:
        self._anchor_px = tip_px.copy()
        self._anchor_p = tip_p.copy()

    def correction(self, error_px: np.ndarray) -> np.ndarray:
        """XY step (m) towards removing ``error_px``: ``gain * J^-1 error``, length-limited."""
        dp = self.s.servo_gain * np.linalg.solve(self.J, np.asarray(error_px, float))
        n = float(np.linalg.norm(dp))
        if n > self.s.max_step_m:
            dp *= self.s.max_step_m / n
        return dp


@dataclass(frozen=True)
class ServoStep:
    error_px: np.ndarray  # goal - tip
    waypoint_xy: np.ndarray  # m
    jacobian_updated: bool


class VisualServo2D:
    """XY waypoints that bring the tip onto a clicked microscope pixel."""

    def __init__(self, settings: ServoSettings | None = None, J0: np.ndarray | None = None) -> None:
        self.jacobian = BroydenJacobian(settings, J0)
        self.goal_px: np.ndarray | None = None

    def set_goal(self, goal_px: np.ndarray) -> None:
        self.goal_px = np.asarray(goal_px, float).copy()

    def update(self, tip_px: np.ndarray, tip_p_at_capture: np.ndarray, learn: bool = True) -> ServoStep:
        """``learn``: the tip was seen, so the pair may update the image Jacobian."""
        if self.goal_px is None:
            raise RuntimeError("no microscope goal set")
        updated = self.jacobian.observe(tip_px, tip_p_at_capture) if learn else False
        err = self.goal_px - np.asarray(tip_px, float)
        wp = np.asarray(tip_p_at_capture, float)[:2] + self.jacobian.correction(err)
        return ServoStep(err, wp, updated)
