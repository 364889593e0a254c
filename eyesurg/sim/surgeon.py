"""The simulated surgeon of the robot-assisted baseline: a hand that steers the robot in steady-hand mode.

* ``PhysiologicalTremor``: a deterministic 3D hand tremor (sum of sinusoids in the 8-12 Hz band,
  amplitude ~180 µm freehand: ``amplitude = sqrt(2) x RMS`` per axis) plus slow drift.
* ``SimulatedOperator``: the human (a ``HandInput``).  It sees what a surgeon sees, with a reaction
  delay and localisation noise: the tip and goal in the microscope view and the tip, layers and goal
  in the B-scan; it never reads ground truth.  Its hand-eye mapping is a belief that it refines
  from what it sees (the same Broyden rule a visuomotor adaptation would follow).  The hand is
  where the operator means it to be (integrating the velocity they push for) plus tremor, and
  presses on the handle through the contact stiffness: ``F = k_contact (x_hand - x_tool)``.  With
  ``v = pedal * admittance * F`` (``CooperativeController``) the tool follows the hand as a
  first-order low-pass of bandwidth ``pedal * admittance * k_contact``, so the tool's tremor is the
  freehand tremor scaled by the gain (about ``gain * k_contact / (2 pi f)`` at tremor frequency ``f``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import cast

import numpy as np

from services.robot.logic.assisted import OperatorOutput, OperatorPhase
from services.robot.logic.kinematics import Kinematics, perpendicular_basis, rodrigues
from services.robot.logic.servo import BroydenJacobian
from services.robot.logic.settings import AssistSettings, RobotSettings, ServoSettings
from services.robot.logic.types import BScanPerception, MicroscopeDetection, RobotState


class PhysiologicalTremor:
    def __init__(self, settings: AssistSettings | None = None, seed: int | None = None) -> None:
        s = settings or AssistSettings()
        rng = np.random.default_rng(s.seed if seed is None else seed)
        self._parts = []
        for amp, freqs in ((s.tremor_amplitude_m, s.tremor_freqs_hz), (s.drift_amplitude_m, s.drift_freqs_hz)):
            f = np.asarray(freqs, float)[None, :] * rng.uniform(0.95, 1.05, (3, len(freqs)))
            w = rng.uniform(0.5, 1.0, (3, len(freqs)))
            a = amp * w / np.linalg.norm(w, axis=1, keepdims=True)  # per axis: sum a_i^2 = amp^2
            phi = rng.uniform(0.0, 2 * np.pi, (3, len(freqs)))
            self._parts.append((a, 2 * np.pi * f, phi))

    def displacement(self, t: float, drift: bool = True) -> np.ndarray:
        """Hand displacement (m) at time ``t`` (the freehand tremor, plus drift if asked)."""
        parts = self._parts if drift else self._parts[:1]
        return sum(np.sum(a * np.sin(w * t + phi), axis=1) for a, w, phi in parts)


@dataclass(frozen=True)
class _Seen:
    t: float
    tip_px: np.ndarray | None
    tip_p: np.ndarray  # proprioception: where the hand (tool) was when this was seen
    to_ilm: float | None
    tip_row: float | None
    depth_spacing: float | None
    to_rpe: float | None = None  # tip height above the RPE below it


class SimulatedOperator:
    """A surgeon model performing the two paper tasks by hand in steady-hand mode."""

    MAX_REACH_M = 200e-6  # how far the hand runs ahead of a tool that the supervisor holds

    def __init__(
        self,
        settings: AssistSettings | None = None,
        kinematics: Kinematics | None = None,
        microscope_goal_px: tuple[float, float] | None = None,
        hover_m: float = 30e-6,
    ) -> None:
        self.s = settings or AssistSettings()
        self.kin = kinematics or Kinematics()
        self.rng = np.random.default_rng(self.s.seed + 1)
        self.tremor = PhysiologicalTremor(self.s)
        self.goal_px = None if microscope_goal_px is None else np.asarray(microscope_goal_px, float)
        self.goal_row: float | None = None
        self.goal_above_rpe_m: float | None = None
        self.hover_m = hover_m
        c, sn = np.cos(self.s.image_rotation_error_rad), np.sin(self.s.image_rotation_error_rad)
        J0 = self.s.image_scale_px_per_m * np.array([[c, -sn], [sn, c]])
        self.mapping = BroydenJacobian(ServoSettings(servo_gain=1.0, max_step_m=1.0), J0)
        # Pushing-direction error: a rotation of the needle axis about an axis perpendicular to it,
        # drawn once per operator: direction uniform, size uniform in [0.5, 1.5] x axis_error_rad.
        phi = self.rng.uniform(0.0, 2.0 * np.pi)
        size = self.s.axis_error_rad * self.rng.uniform(0.5, 1.5)
        self._push_error = size * np.array([np.cos(phi), np.sin(phi)])
        # Where the operator believes the glass tip is, relative to where it is: constant per operator.
        self._bias_px = self.s.perception_bias_px * self.rng.normal(size=2)
        self._seen: deque[_Seen] = deque()
        self._last_det: MicroscopeDetection | None = None
        self._last_bscan: BScanPerception | None = None
        self.phase = OperatorPhase.NAVIGATE
        self._x_intent: np.ndarray | None = None
        self._t_prev: float | None = None
        self._insert_start: np.ndarray | None = None  # tip where the insertion began (proprioception)

    def set_microscope_goal(self, px: tuple[float, float]) -> None:
        """The point the operator means to bring the tip over (they navigate once it is set)."""
        self.goal_px = np.asarray(px, float).copy()

    def set_bscan_goal(self, col_row: tuple[float, float]) -> None:
        """The operator's subretinal goal.  They aim for its height above the RPE as they see it
        in the latest B-scan (so for the tissue, as it moves), or for its row if the RPE is unknown."""
        self.goal_row = float(col_row[1])
        b = self._last_bscan
        rpe = b.rpe_at(col_row[0]) if b is not None else None
        self.goal_above_rpe_m = (
            None if rpe is None else (rpe - self.goal_row) * cast(BScanPerception, b).geometry.depth_spacing_m
        )
        if self.phase is OperatorPhase.WAIT_GOAL:
            self._start_insert()

    def _start_insert(self) -> None:
        self.phase = OperatorPhase.INSERT
        self._insert_start = None  # set from the pose at the next step

    def _push_direction(self, d: np.ndarray) -> np.ndarray:
        """Where the operator pushes when they mean to push along the needle axis ``d``."""
        return rodrigues(perpendicular_basis(d) @ self._push_error) @ d

    def retract(self) -> None:
        """Pull the needle back along (what the operator takes for) its axis, out of the retina."""
        self.phase = OperatorPhase.RETRACT

    def regrip(self) -> None:
        """The hand re-settles on the handle (after an e-stop): no force stored from before."""
        self._x_intent = None

    def _perceive(self, t: float, p: np.ndarray) -> _Seen | None:
        det, b = self._last_det, self._last_bscan
        tip_px = None
        if det is not None and det.tip_px is not None:
            tip_px = np.asarray(det.tip_px, float) + self._bias_px + self.rng.normal(0.0, self.s.perception_noise_px, 2)
        to_ilm = tip_row = dz = to_rpe = None
        if b is not None and b.tip_px is not None:
            dz = b.geometry.depth_spacing_m
            tip_row = float(b.tip_px[1]) + float(self.rng.normal(0.0, self.s.perception_noise_px))
            ilm, rpe = b.ilm_at(b.tip_px[0]), b.rpe_at(b.tip_px[0])
            to_ilm = None if ilm is None else (ilm - tip_row) * dz
            to_rpe = None if rpe is None else (rpe - tip_row) * dz
        self._seen.append(_Seen(t, tip_px, p.copy(), to_ilm, tip_row, dz, to_rpe))
        while len(self._seen) > 1 and self._seen[1].t <= t - self.s.reaction_time_s:
            self._seen.popleft()
        seen = self._seen[0]
        return seen if seen.t <= t - self.s.reaction_time_s + 1e-9 else None

    def step(
        self,
        t: float,
        robot: RobotState,
        detection: MicroscopeDetection | None = None,
        bscan: BScanPerception | None = None,
    ) -> OperatorOutput:
        s = self.s
        if detection is not None:
            self._last_det = detection
        if bscan is not None:
            self._last_bscan = bscan
        pose = self.kin.measured_cp(robot.q)
        seen = self._perceive(t, pose.p)
        v = np.zeros(3)
        err_px = None
        vmax = s.human_max_speed_m_s
        remaining: float | None  # how much deeper the operator wants the tip (None: no idea)
        if (
            seen is not None
            and self.phase in (OperatorPhase.NAVIGATE, OperatorPhase.WAIT_GOAL)
            and self.goal_px is not None
        ):  # navigating, or holding above the goal
            xy_ok = depth_ok = False
            if seen.tip_px is not None:
                self.mapping.observe(seen.tip_px, seen.tip_p)
                e = self.goal_px - seen.tip_px
                err_px = float(np.linalg.norm(e))
                if err_px > s.accept_px:
                    v[:2] = s.human_gain_1_s * np.linalg.solve(self.mapping.J, e)
                else:
                    xy_ok = True
            if seen.to_ilm is not None and (err_px is not None and err_px < 10 * s.accept_px):
                remaining = seen.to_ilm - self.hover_m
                if abs(remaining) > s.accept_depth_m:
                    v[2] = -s.human_gain_1_s * remaining
                else:
                    depth_ok = True
            if self.phase is OperatorPhase.NAVIGATE and xy_ok and depth_ok:  # satisfied: on to the B-scan goal
                if self.goal_row is not None:
                    self._start_insert()
                else:
                    self.phase = OperatorPhase.WAIT_GOAL
        elif self.phase is OperatorPhase.RETRACT:
            vmax = s.human_insert_speed_m_s
            start = self._insert_start if self._insert_start is not None else pose.p
            behind = float((start - pose.p) @ pose.d)  # how far back past the insertion start
            above = seen.to_ilm if seen is not None else None
            if (above is not None and above >= self.hover_m) or behind >= self.hover_m:
                self.phase = OperatorPhase.DONE
            else:
                v = -vmax * self._push_direction(pose.d)
        elif (
            seen is not None and self.phase in (OperatorPhase.INSERT, OperatorPhase.HOLD) and self.goal_row is not None
        ):  # inserting, or holding the depth for the injection
            vmax = s.human_insert_speed_m_s
            if self._insert_start is None:
                self._insert_start = pose.p.copy()
            # How much deeper the operator wants the tip: to the clicked row, and no closer to the
            # RPE than the goal was (the tissue moves); whichever comes first.
            wants = []
            if seen.tip_row is not None and seen.depth_spacing is not None:
                wants.append((self.goal_row - seen.tip_row) * seen.depth_spacing)
            if self.goal_above_rpe_m is not None and seen.to_rpe is not None:
                wants.append(seen.to_rpe - self.goal_above_rpe_m)
            remaining = min(wants) if wants else None
            if remaining is not None:
                if abs(remaining) > s.accept_depth_m:  # push in, or pull back when too deep
                    along = s.human_gain_1_s * remaining / max(abs(float(pose.d[2])), 0.2)
                    v = float(np.clip(along, -vmax, vmax)) * self._push_direction(pose.d)
                elif self.phase is OperatorPhase.INSERT:
                    self.phase = OperatorPhase.HOLD
        n = float(np.linalg.norm(v))
        if n > vmax:
            v *= vmax / n
        if self._x_intent is None:
            self._x_intent = pose.p.copy()
        dt = 0.0 if self._t_prev is None else max(0.0, t - self._t_prev)
        self._t_prev = t
        # The hand follows the intended velocity and, where the tool does not follow (a supervisor
        # stop, the admittance lag), relaxes onto the handle instead of building up force.
        self._x_intent = self._x_intent + dt * v - min(1.0, dt / s.hand_relax_s) * (self._x_intent - pose.p)
        gap = self._x_intent - pose.p
        if np.linalg.norm(gap) > self.MAX_REACH_M:  # the hand cannot run away from a stopped tool
            self._x_intent = pose.p + gap * (self.MAX_REACH_M / np.linalg.norm(gap))
        x_hand = self._x_intent + self.tremor.displacement(t)
        force = s.contact_stiffness_n_m * (x_hand - pose.p)
        to_ilm = seen.to_ilm if seen is not None else None
        return OperatorOutput(force, v, self.phase, err_px, to_ilm)


def simulated_surgeon(
    settings: RobotSettings, kinematics: Kinematics, microscope_goal_px: tuple[float, float] | None = None
) -> SimulatedOperator:
    """The surgeon of the paper's robot-assisted trials, with the robot's settings for the task."""
    return SimulatedOperator(settings.assist, kinematics, microscope_goal_px, settings.workflow.navigation.hover_m)
