"""Broyden image-Jacobian estimation and 2D visual servoing on a synthetic camera."""

from __future__ import annotations

import numpy as np
import pytest

from eyesurg.sim.plant import SyntheticCamera
from services.robot.logic.servo import BroydenJacobian, VisualServo2D
from services.robot.logic.settings import ServoSettings

Z0 = -0.03


def _servo_run(
    servo: VisualServo2D, cam: SyntheticCamera, p: np.ndarray, frames: int, rng, speed_per_frame=25e-6, noise_px=0.2
):
    """A point robot that moves towards each new waypoint at a limited speed, one frame at a time."""
    errs = []
    wp = p[:2].copy()
    for _ in range(frames):
        px = cam.project(p) + rng.normal(0.0, noise_px, 2)
        step = servo.update(px, p)
        wp = step.waypoint_xy
        errs.append(float(np.linalg.norm(servo.goal_px - cam.project(p))))
        delta = wp - p[:2]
        n = np.linalg.norm(delta)
        if n > speed_per_frame:
            delta *= speed_per_frame / n
        p = p + np.array([delta[0], delta[1], 0.0])
    return p, np.array(errs)


def test_broyden_converges_to_the_true_jacobian_from_identity():
    cam = SyntheticCamera(rotation_rad=0.7, flip=True)
    J = BroydenJacobian(ServoSettings(), np.eye(2))
    rng = np.random.default_rng(0)
    p = np.array([0.0, 0.0, Z0])
    J_true = cam.jacobian(p)
    err0 = np.linalg.norm(J.J - J_true) / np.linalg.norm(J_true)
    for _ in range(40):
        p_new = p + np.concatenate([rng.normal(0, 150e-6, 2), [0.0]])
        J.observe(cam.project(p), p)
        J.observe(cam.project(p_new), p_new)
        p = p_new
    rel = np.linalg.norm(J.J - cam.jacobian(p)) / np.linalg.norm(J_true)
    assert err0 > 0.99
    assert rel < 0.05
    assert J.updates > 10


def test_updates_only_after_8px_and_20um():
    cam = SyntheticCamera()
    J = BroydenJacobian(ServoSettings())
    p = np.array([0.0, 0.0, Z0])
    J.observe(cam.project(p), p)
    small = p + np.array([15e-6, 0.0, 0.0])  # ~1 px, 15 µm: neither threshold
    assert not J.observe(cam.project(small), small)
    assert J.updates == 0
    big = p + np.array([150e-6, 0.0, 0.0])  # ~11 px, 150 µm: both
    assert J.observe(cam.project(big), big)
    assert J.updates == 1
    # Large pixel motion with (almost) no robot motion: the camera moved; re-anchor, no update.
    assert not J.observe(cam.project(big) + np.array([30.0, 0.0]), big + np.array([1e-6, 0, 0]))
    assert J.updates == 1
    # Motion along Z is not explained by the XY Jacobian: re-anchor, no update.
    down = big + np.array([200e-6, 0.0, -100e-6])
    assert not J.observe(cam.project(down), down)
    assert J.updates == 1


def test_broyden_step_is_the_paper_formula():
    s = ServoSettings(beta=0.5)
    J = BroydenJacobian(s, np.eye(2))
    di, dp = np.array([10.0, -4.0]), np.array([1e-4, 2e-4])
    expected = np.eye(2) + 0.5 * np.outer(di - dp, dp) / (dp @ dp)
    assert J.update(di, dp)
    np.testing.assert_allclose(J.J, expected)


def test_singular_initial_jacobian_is_refused():
    with pytest.raises(ValueError):
        BroydenJacobian(ServoSettings(), np.zeros((2, 2)))


def test_correction_is_length_limited():
    J = BroydenJacobian(ServoSettings(max_step_m=300e-6), np.eye(2))
    dp = J.correction(np.array([100.0, 0.0]))  # identity: 100 px -> 100 m, clamped
    assert np.linalg.norm(dp) == pytest.approx(300e-6)


def test_servo_reaches_the_goal_from_identity_and_after_a_magnification_change():
    cam = SyntheticCamera(rotation_rad=0.5)
    servo = VisualServo2D(ServoSettings(), np.eye(2))
    rng = np.random.default_rng(1)
    p = np.array([0.2e-3, -0.3e-3, Z0])
    servo.set_goal(cam.project(np.array([1.2e-3, 0.5e-3, Z0])))  # ~95 px away
    p, errs = _servo_run(servo, cam, p, 300, rng)
    assert errs[-20:].max() < 1.0
    J_before = servo.jacobian.J.copy()
    # The surgeon zooms in (x1.6) and moves the microscope (image offset) mid-navigation.
    cam.scale_px_per_m *= 1.6
    cam.offset_px = cam.offset_px + np.array([25.0, -15.0])
    servo.set_goal(servo.goal_px + np.array([-60.0, 40.0]))
    p, errs = _servo_run(servo, cam, p, 300, rng)
    assert errs[0] > 20.0
    assert errs[-20:].max() < 1.0
    J_true = cam.jacobian(p)
    assert np.linalg.norm(servo.jacobian.J - J_true) < np.linalg.norm(J_before - J_true)


def test_servo_keeps_working_with_distortion_far_from_the_centre():
    cam = SyntheticCamera(rotation_rad=-1.0, distortion_per_m2=2e4)  # ~2 % at 1 mm
    servo = VisualServo2D(ServoSettings(), np.eye(2))
    rng = np.random.default_rng(2)
    p = np.array([-1.0e-3, 0.8e-3, Z0])
    servo.set_goal(cam.project(np.array([1.0e-3, -0.6e-3, Z0])))
    p, errs = _servo_run(servo, cam, p, 400, rng)
    assert errs[-20:].max() < 1.0
