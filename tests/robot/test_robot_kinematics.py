"""Kinematics of the command path: Jacobian, twist -> joint velocities, limits, RCM error."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot.logic.kinematics import Kinematics, axis_offset, perpendicular_basis, rodrigues

KIN = Kinematics()
RNG = np.random.default_rng(7)
QS = [np.zeros(5)] + [np.concatenate([RNG.uniform(-0.01, 0.01, 3), RNG.uniform(-0.3, 0.3, 2)]) for _ in range(5)]


def _rot_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a small rotation."""
    A = 0.5 * (R - R.T)
    return np.array([A[2, 1], A[0, 2], A[1, 0]])


@pytest.mark.parametrize("q", QS)
def test_jacobian_matches_finite_differences(q):
    J = KIN.jacobian(q)
    h = 1e-7
    p0, R0 = KIN.model.fk(q)
    for j in range(5):
        dq = np.zeros(5)
        dq[j] = h
        pp, Rp = KIN.model.fk(q + dq)
        pm, Rm = KIN.model.fk(q - dq)
        v_fd = (pp - pm) / (2 * h)
        w_fd = (_rot_log(Rp @ R0.T) - _rot_log(Rm @ R0.T)) / (2 * h)
        np.testing.assert_allclose(J[:3, j], v_fd, atol=1e-7)
        np.testing.assert_allclose(J[3:, j], w_fd, atol=1e-6)


@pytest.mark.parametrize("q", QS)
def test_needle_direction_derivative_is_w_cross_d(q):
    qdot = RNG.normal(size=5) * np.array([1e-3] * 3 + [0.05] * 2)
    h = 1e-6
    d_fd = (KIN.needle_direction(q + h * qdot) - KIN.needle_direction(q - h * qdot)) / (2 * h)
    w = KIN.twist(q, qdot)[3:]
    np.testing.assert_allclose(d_fd, np.cross(w, KIN.needle_direction(q)), atol=1e-8)


@pytest.mark.parametrize("q", QS)
def test_joint_velocities_realise_the_twist_without_spin(q):
    v = np.array([3e-4, -2e-4, 1e-4])
    d = KIN.needle_direction(q)
    w_perp = np.cross(d, [0.02, -0.03, 0.01])
    w = w_perp + 0.05 * d  # the spin part is not actuated and must be ignored
    qdot = KIN.joint_velocities(v, w, q)
    tw = KIN.twist(q, qdot)
    np.testing.assert_allclose(tw[:3], v, atol=1e-12)
    tw_perp = tw[3:] - np.dot(tw[3:], d) * d
    np.testing.assert_allclose(tw_perp, w_perp, atol=1e-12)


@pytest.mark.parametrize("q", QS)
def test_tool_twist_map_round_trip(q):
    u = np.array([2e-4, -1e-4, 3e-4, 0.01, -0.02])
    M = KIN.tool_twist_map(q)
    np.testing.assert_allclose(KIN.tool_twist_of(q, M @ u), u, atol=1e-12)
    pose = KIN.measured_cp(q)
    tw = KIN.twist(q, M @ u)
    np.testing.assert_allclose(tw[:3], pose.R @ u[:3], atol=1e-12)  # nu is in the tool frame
    w_perp = tw[3:] - np.dot(tw[3:], pose.d) * pose.d  # about the needle axis: not actuated
    np.testing.assert_allclose(w_perp, pose.R[:, :2] @ u[3:], atol=1e-12)


def test_measured_cp_direction_is_minus_tool_z():
    pose = KIN.measured_cp(QS[2])
    np.testing.assert_allclose(pose.d, KIN.needle_direction(QS[2]))
    np.testing.assert_allclose(pose.R.T @ pose.R, np.eye(3), atol=1e-12)


def test_scale_to_limits_keeps_direction():
    q = QS[1]
    qdot = KIN.joint_velocities(np.array([0.02, 0.0, -0.01]), np.zeros(3), q)
    assert np.any(np.abs(qdot) > KIN.qd_max)
    scaled, factor = KIN.scale_to_limits(qdot)
    assert np.all(np.abs(scaled) <= KIN.qd_max + 1e-15)
    np.testing.assert_allclose(scaled, factor * qdot)
    assert 0 < factor < 1


def test_servo_cv_refuses_motion_past_a_joint_limit():
    q = np.array([0.05 - 1e-6, 0.0, 0.0, 0.0, 0.0])  # x stage at its upper limit
    qdot = KIN.servo_cv(np.array([1e-3, 0.0, 0.0]), np.zeros(3), q, dt=0.02)
    np.testing.assert_array_equal(qdot, np.zeros(5))
    back = KIN.servo_cv(np.array([-1e-3, 0.0, 0.0]), np.zeros(3), q, dt=0.02)
    assert back[0] < 0
    assert KIN.limit_violations(q, np.array([1e-3, 0, 0, 0, 0]), 0.02) == [0]


def test_rcm_error_vector_and_helpers():
    q = QS[3]
    pose = KIN.measured_cp(q)
    p_rcm = pose.p - 0.015 * pose.d + np.array([1e-5, -2e-5, 0.0])
    e = KIN.rcm_error_vector(q, p_rcm)
    assert abs(np.dot(e, pose.d)) < 1e-15
    assert np.linalg.norm(e) == pytest.approx(KIN.rcm_error(q, p_rcm), rel=1e-12)
    assert np.linalg.norm(axis_offset(pose.p + 3 * pose.d, pose.p, pose.d)) < 1e-15
    B = perpendicular_basis(pose.d)
    np.testing.assert_allclose(B.T @ B, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(B.T @ pose.d, 0.0, atol=1e-12)
    w = np.array([0.1, -0.2, 0.3])
    R = rodrigues(w)
    np.testing.assert_allclose(R @ w, w, atol=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
