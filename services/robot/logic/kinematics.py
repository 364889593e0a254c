"""The command path's kinematics, named as surgical robot stacks (CRTK) name them.

Wraps ``shared.kinematics.RobotModel`` (forward kinematics, Jacobian, twist -> joint velocity)
without duplicating it and adds what the controllers need around it: the tool pose as one object
(``measured_cp``), the tool-frame basis, the RCM error as a vector, the linear map from a
tool-frame twist to joint velocities, and ``servo_cv``: a desired tip twist turned into joint
velocities that respect the velocity limits (uniform scaling, so the direction of motion, and
with it the RCM, is kept) and the joint limits (no motion further out of a limit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.kinematics import N_JOINTS, RobotModel


@dataclass(frozen=True)
class ToolPose:
    """Tool-tip pose (CRTK ``measured_cp``): position, orientation and needle direction."""

    p: np.ndarray  # (3,) m, tip position in the robot's spatial frame
    R: np.ndarray  # (3, 3) tool frame; its z axis points from the tip back to the handle

    @property
    def d(self) -> np.ndarray:
        """Needle direction: unit vector from the handle towards the tip."""
        return -self.R[:, 2]


class Kinematics:
    """Kinematics helpers over a ``RobotModel`` (the robot's own model is the one source)."""

    def __init__(self, model: RobotModel | None = None) -> None:
        self.model = model or RobotModel()

    @property
    def qd_max(self) -> np.ndarray:
        return np.asarray(self.model.qd_max, dtype=float)

    def measured_cp(self, q: np.ndarray) -> ToolPose:
        p, R = self.model.fk(np.asarray(q, dtype=float))
        return ToolPose(p, R)

    def tip(self, q: np.ndarray) -> np.ndarray:
        return self.model.tip(q)

    def needle_direction(self, q: np.ndarray) -> np.ndarray:
        return self.model.needle_direction(q)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        return self.model.jacobian(q)

    def tip_velocity(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        return self.model.jacobian(q)[:3] @ np.asarray(qdot, dtype=float)

    def twist(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """Spatial tip twist ``[v; w]`` produced by ``qdot`` at ``q``."""
        return self.model.jacobian(q) @ np.asarray(qdot, dtype=float)

    def joint_velocities(self, v: np.ndarray, w: np.ndarray, q: np.ndarray) -> np.ndarray:
        return self.model.joint_velocities(np.asarray(v, float), np.asarray(w, float), q)

    def tool_twist_map(self, q: np.ndarray) -> np.ndarray:
        """5x5 ``M`` with ``qdot = M [nu; omega_xy]`` for a tool-frame twist.

        ``nu`` is the tip's linear velocity in the tool frame and ``omega_xy`` the angular
        velocity about the tool's x and y axes (none about the needle axis, which the robot does
        not actuate).  Built column by column from ``RobotModel.joint_velocities``, which is
        linear in the twist.
        """
        R = self.model.rotation(np.asarray(q, dtype=float))
        M = np.empty((N_JOINTS, 5))
        zero = np.zeros(3)
        for j in range(3):
            M[:, j] = self.model.joint_velocities(R[:, j], zero, q)
        M[:, 3] = self.model.joint_velocities(zero, R[:, 0], q)
        M[:, 4] = self.model.joint_velocities(zero, R[:, 1], q)
        return M

    def tool_twist_of(self, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        """Inverse of ``tool_twist_map``: the tool-frame twist ``[nu; omega_xy]`` of ``qdot``."""
        R = self.model.rotation(np.asarray(q, dtype=float))
        tw = self.twist(q, qdot)
        return np.concatenate([R.T @ tw[:3], (R.T @ tw[3:])[:2]])

    # ---- limits ------------------------------------------------------------------------------

    def scale_to_limits(self, qdot: np.ndarray, qd_max: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        """Scale ``qdot`` uniformly so that no joint exceeds its velocity limit."""
        lim = self.qd_max if qd_max is None else np.asarray(qd_max, dtype=float)
        qdot = np.asarray(qdot, dtype=float)
        ratio = float(np.max(np.abs(qdot) / lim))
        if ratio <= 1.0:
            return qdot.copy(), 1.0
        return qdot / ratio, 1.0 / ratio

    def limit_violations(self, q: np.ndarray, qdot: np.ndarray, dt: float) -> list[int]:
        """Joints that ``qdot`` would drive past (or further past) a position limit in ``dt``."""
        q = np.asarray(q, dtype=float)
        q_next = q + dt * np.asarray(qdot, dtype=float)
        out = []
        for i in range(N_JOINTS):
            if q_next[i] > self.model.q_max[i] and qdot[i] > 0:
                out.append(i)
            elif q_next[i] < self.model.q_min[i] and qdot[i] < 0:
                out.append(i)
        return out

    def servo_cv(self, v: np.ndarray, w: np.ndarray, q: np.ndarray, dt: float) -> np.ndarray:
        """Joint velocities for the tip twist ``(v, w)``, within velocity and joint limits.

        Velocity limits scale the whole vector; a motion that would leave the joint range is
        replaced by no motion (zeroing single joints would distort the twist and break the RCM).
        """
        qdot, _ = self.scale_to_limits(self.joint_velocities(v, w, q))
        if self.limit_violations(q, qdot, dt):
            return np.zeros(N_JOINTS)
        return qdot

    # ---- constraint errors -------------------------------------------------------------------

    def rcm_error_vector(self, q: np.ndarray, p_rcm: np.ndarray) -> np.ndarray:
        """Vector from the needle's axis line to the sclera entry point (perpendicular to it)."""
        pose = self.measured_cp(q)
        return axis_offset(np.asarray(p_rcm, float), pose.p, pose.d)

    def rcm_error(self, q: np.ndarray, p_rcm: np.ndarray) -> float:
        return self.model.rcm_error(q, p_rcm)


def axis_offset(point: np.ndarray, line_point: np.ndarray, line_dir: np.ndarray) -> np.ndarray:
    """Perpendicular offset of ``point`` from the line through ``line_point`` along unit ``line_dir``."""
    r = point - line_point
    return r - np.dot(r, line_dir) * line_dir


def perpendicular_basis(u: np.ndarray) -> np.ndarray:
    """3x2 orthonormal basis of the plane perpendicular to unit vector ``u``."""
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return np.column_stack([e1, e2])


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w`` (rad)."""
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)
