"""Kinematics of the 5-DOF Steady-Hand Eye Robot (SHER) as modelled by this project.

Joints ``q = [x, y, z, roll, tilt]``: three Cartesian stages (m) carrying a roll joint about the
spatial X axis and a tilt joint about the rolled Y axis (rad).  The tool (a glass pipette) is
mounted with a fixed inclination ``mount_tilt`` so that at ``roll = tilt = 0`` it points down and
forward at the retina.  With ``R(q) = Rx(roll) Ry(tilt) Ry(mount_tilt)`` the tool-tip is

    p(q) = [x, y, z] + R(q) [0, 0, -L]

and the needle direction (handle to tip) is ``d(q) = -R(q) e_z``.  Five joints give the tip
position plus the needle direction; spin about the needle axis is not actuated, which is why the
controllers constrain it to zero.

Both the twin's simulated robot and the controllers use this model; a lab with a different
robot supplies its own ``RobotModel`` with the same methods.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.geometry import rot_x, rot_y

N_JOINTS = 5
JOINT_NAMES = ("x", "y", "z", "roll", "tilt")


@dataclass(frozen=True)
class RobotModel:
    tool_length: float = 0.040  # m, from the roll/tilt centre to the needle tip
    mount_tilt: float = np.deg2rad(-40.0)  # rad, fixed tool inclination about Y
    q_min: np.ndarray = field(default_factory=lambda: np.array([-0.05, -0.05, -0.05, np.deg2rad(-30), np.deg2rad(-30)]))
    q_max: np.ndarray = field(default_factory=lambda: np.array([0.05, 0.05, 0.05, np.deg2rad(30), np.deg2rad(30)]))
    qd_max: np.ndarray = field(default_factory=lambda: np.array([0.005, 0.005, 0.005, np.deg2rad(10), np.deg2rad(10)]))

    def rotation(self, q: np.ndarray) -> np.ndarray:
        return rot_x(q[3]) @ rot_y(q[4]) @ rot_y(self.mount_tilt)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool-tip position (m) and orientation (3x3) in the robot's spatial frame."""
        q = np.asarray(q, dtype=float)
        R = self.rotation(q)
        p = q[:3] + R @ np.array([0.0, 0.0, -self.tool_length])
        return p, R

    def tip(self, q: np.ndarray) -> np.ndarray:
        return self.fk(q)[0]

    def needle_direction(self, q: np.ndarray) -> np.ndarray:
        """Unit vector from the handle towards the tip."""
        return -self.rotation(np.asarray(q, dtype=float))[:, 2]

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Spatial 6x5 Jacobian: ``[v; w] = J(q) qdot`` for the tool-tip (v) and tool (w)."""
        q = np.asarray(q, dtype=float)
        Rx = rot_x(q[3])
        R = self.rotation(q)
        r = R @ np.array([0.0, 0.0, -self.tool_length])  # stage centre -> tip
        w_roll = np.array([1.0, 0.0, 0.0])
        w_tilt = Rx @ np.array([0.0, 1.0, 0.0])
        J = np.zeros((6, N_JOINTS))
        J[:3, :3] = np.eye(3)
        J[:3, 3] = np.cross(w_roll, r)
        J[:3, 4] = np.cross(w_tilt, r)
        J[3:, 3] = w_roll
        J[3:, 4] = w_tilt
        return J

    def joint_velocities(self, v: np.ndarray, w: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Joint velocities that best realise the tip twist ``(v, w)`` (spatial frame).

        The component of ``w`` about the needle axis is not actuated and is ignored; the rest is
        solved exactly when the Jacobian is non-singular (the 5x5 system is square).
        """
        J = self.jacobian(q)
        d = self.needle_direction(q)
        w_perp = w - np.dot(w, d) * d
        # Express the angular rows in a basis orthogonal to the needle axis (2 rows).
        e1 = np.cross(d, [0.0, 0.0, 1.0])
        if np.linalg.norm(e1) < 1e-6:
            e1 = np.cross(d, [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d, e1)
        A = np.vstack([J[:3], e1 @ J[3:], e2 @ J[3:]])
        b = np.concatenate([v, [e1 @ w_perp, e2 @ w_perp]])
        return np.linalg.solve(A, b)

    def within_limits(self, q: np.ndarray) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.q_min) and np.all(q <= self.q_max))

    def rcm_error(self, q: np.ndarray, p_rcm: np.ndarray) -> float:
        """Distance (m) from the sclera entry point to the needle's axis line."""
        p, _ = self.fk(q)
        d = self.needle_direction(q)
        r = np.asarray(p_rcm, dtype=float) - p
        return float(np.linalg.norm(r - np.dot(r, d) * d))
