"""Robot-assisted ("steady-hand") control: the surgeon's hand on the tool handle drives the robot.

In the paper's robot-assisted mode the surgeon holds the tool handle and the robot moves with a
velocity proportional to the handle force, the proportion set with a foot pedal (cooperative,
"steady-hand" control).  ``CooperativeController`` is the robot's side: the admittance law
``v = pedal * admittance * F`` with the needle pivoting about the sclera point (a virtual RCM),
mapped to joint velocities.  ``HandInput`` is the hand's side as the robot sees it: the force on
the handle each cycle (a lab reads it from the handle's force sensor; the trials use the simulated
surgeon in ``eyesurg.sim.surgeon``), so autonomous and robot-assisted trials run through the same
supervisor and are scored on the same metrics.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.robot.logic.kinematics import Kinematics, axis_offset
from services.robot.logic.settings import AssistSettings
from services.robot.logic.types import BScanPerception, JointVelocityCommand, MicroscopeDetection, RobotState


class CooperativeController:
    """Steady-hand admittance control with a virtual RCM: handle force -> joint velocities."""

    def __init__(
        self, settings: AssistSettings | None = None, kinematics: Kinematics | None = None, dt: float = 0.02
    ) -> None:
        self.s = settings or AssistSettings()
        self.kin = kinematics or Kinematics()
        self.dt = dt

    @property
    def gain(self) -> float:
        return self.s.pedal_gain * self.s.admittance_m_s_n

    def step(
        self, t: float, q: np.ndarray, force: np.ndarray, p_rcm: np.ndarray | None, pedal_gain: float | None = None
    ) -> JointVelocityCommand:
        pedal = self.s.pedal_gain if pedal_gain is None else float(np.clip(pedal_gain, 0.0, 1.0))
        v = pedal * self.s.admittance_m_s_n * np.asarray(force, float)
        pose = self.kin.measured_cp(q)
        w = np.zeros(3)
        if p_rcm is not None:
            d = pose.d
            a = max(float((pose.p - p_rcm) @ d), 1e-3)  # tip's distance ahead of the sclera point
            d_dot = (v - (v @ d) * d) / a
            e = axis_offset(np.asarray(p_rcm, float), pose.p, d)
            d_dot = d_dot - self.s.rcm_gain_1_s * e / a
            w = np.cross(d, d_dot)
        qdot = self.kin.servo_cv(v, w, q, self.dt)
        return JointVelocityCommand(t, qdot, "assist", 0, self.kin.twist(q, qdot))


class OperatorPhase(str, enum.Enum):
    NAVIGATE = "navigate"
    WAIT_GOAL = "wait_bscan_goal"
    INSERT = "insert"
    HOLD = "hold"
    RETRACT = "retract"
    DONE = "done"


@dataclass(frozen=True)
class OperatorOutput:
    force: np.ndarray  # (3,) N on the handle
    intended_velocity: np.ndarray  # (3,) m/s the operator is pushing for
    phase: OperatorPhase
    pixel_error_px: float | None
    tip_to_ilm_m: float | None


class HandInput(Protocol):
    """The surgeon's hand on the handle: what it pushes with each cycle, given what the screens show."""

    phase: OperatorPhase

    def step(
        self,
        t: float,
        robot: RobotState,
        detection: MicroscopeDetection | None = None,
        bscan: BScanPerception | None = None,
    ) -> OperatorOutput: ...

    def set_microscope_goal(self, px: tuple[float, float]) -> None: ...

    def set_bscan_goal(self, col_row: tuple[float, float]) -> None: ...

    def retract(self) -> None: ...

    def regrip(self) -> None: ...
