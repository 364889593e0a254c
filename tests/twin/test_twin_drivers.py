"""Simulated drivers: interfaces, timing, robot dynamics and limits, determinism, truth messages."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from shared.clock import SimClock
from shared.devices import (
    CameraDriver,
    Frame,
    OCTScanner,
    OperatingState,
    RawBScan,
    RobotDriver,
    ScanCommand,
    make_camera,
    make_robot,
    make_scanner,
)
from shared.twin.drivers import SimCamera, SimOCTScanner, SimRobot
from shared.twin.rig import Rig
from shared.twin.tool import ToolTruth


def test_registered_backends_implement_the_interfaces(rig: Rig) -> None:
    clk = SimClock()
    robot = make_robot("sim", clock=clk, rig=rig)
    cam = make_camera("sim", clock=clk, rig=rig, truth=robot.truth_at)
    sc = make_scanner("sim", clock=clk, rig=rig, truth=robot.truth_at)
    assert isinstance(robot, RobotDriver) and isinstance(robot, SimRobot)
    assert isinstance(cam, CameraDriver) and isinstance(cam, SimCamera)
    assert isinstance(sc, OCTScanner) and isinstance(sc, SimOCTScanner)
    f = cam.read()
    assert isinstance(f, Frame) and f.image.shape == (480, 640, 3) and f.image.dtype == np.uint8
    assert f.capture_time <= clk.now()
    b = sc.acquire()
    assert isinstance(b, RawBScan) and b.image.shape == (1024, 512) and b.image.dtype == np.uint8
    assert b.end_time - b.start_time == pytest.approx(511 / 100e3)
    assert b.depth_spacing == pytest.approx(2.6e-6)
    assert b.aline_spacing == pytest.approx(5.3e-6, rel=0.01)
    lo, hi = sc.voltage_limits()
    assert np.all(lo < hi)


def test_camera_is_30hz_and_oct_period_follows_aline_rate_and_flyback(rig: Rig) -> None:
    clk = SimClock(10.0)
    cam = SimCamera(clock=clk, rig=rig)
    sc = SimOCTScanner(clock=clk, rig=rig)
    t = [cam.read().capture_time for _ in range(4)]
    assert np.allclose(np.diff(t), 1 / 30)
    b = [sc.acquire() for _ in range(3)]
    period = b[1].start_time - b[0].start_time
    assert period == pytest.approx(512 / 100e3 + rig.cfg.galvo.flyback_s)


def test_oct_rate_cap_spaces_bscans_and_rejects_nonsense(rig: Rig) -> None:
    sc = SimOCTScanner(clock=SimClock(10.0), rig=rig, max_rate_hz=20.0)
    b = [sc.acquire() for _ in range(3)]
    assert np.allclose(np.diff([x.start_time for x in b]), 1 / 20)
    assert b[0].end_time - b[0].start_time == pytest.approx(511 / 100e3)  # the sweep itself is unchanged
    for bad in (0.0, -5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="max_rate_hz"):
            SimOCTScanner(clock=SimClock(), rig=rig, max_rate_hz=bad)


def test_scan_voltages_are_clamped(rig: Rig) -> None:
    sc = SimOCTScanner(clock=SimClock(), rig=rig)
    sc.set_scan(ScanCommand(v0=np.array([4.5, 0.0]), dv=np.array([2.0, 0.0])))
    b = sc.acquire()
    assert np.all(b.v0 + b.dv <= 5.0 + 1e-12) and np.all(b.v0 - b.dv >= -5.0 - 1e-12)
    assert b.v0[0] == pytest.approx(3.75) and b.dv[0] == pytest.approx(1.25)  # ends 2.5 and 5.0


def _robot(rig: Rig, t0: float = 0.0) -> tuple[SimRobot, SimClock]:
    clk = SimClock(t0)
    r = SimRobot(clock=clk, rig=rig)
    r.enable()
    return r, clk


def test_robot_latency_servo_lag_and_quantization(rig: Rig) -> None:
    r, clk = _robot(rig)
    cfg = rig.cfg.robot
    q0 = r.measured_js().position.copy()
    v = np.array([0.0, 0.0, -1e-3, 0.0, 0.0])
    r.servo_jv(v)
    clk.advance(cfg.latency_s * 0.9)
    assert np.allclose(r.measured_js().position, q0)  # nothing before the latency
    clk.set(cfg.latency_s + cfg.servo_tau_s)
    js = r.measured_js()
    assert js.velocity[2] == pytest.approx(-1e-3 * (1 - np.exp(-1)), rel=0.02)  # first-order lag
    r.servo_jv(v)
    clk.advance(0.2)
    js = r.measured_js()
    true_q = r.sim.q
    res = cfg.encoder_res_m
    assert np.allclose(js.position[:3] / res, np.round(js.position[:3] / res))
    assert np.all(np.abs(js.position[:3] - true_q[:3]) <= res / 2 + 1e-12)
    assert js.position[2] < q0[2] - 1e-4
    assert r.operating_state() == OperatingState.ENABLED


def test_robot_velocity_and_joint_limits_and_watchdog(rig: Rig) -> None:
    r, clk = _robot(rig)
    m = rig.model
    r.servo_jv(np.array([10 * m.qd_max[0], 0, 0, 0, 0]))
    clk.advance(0.1)
    assert r.measured_js().velocity[0] <= m.qd_max[0] * 1.0001
    # drive roll into its limit
    for _ in range(40):
        r.servo_jv(np.array([0, 0, 0, m.qd_max[3], 0]))
        clk.advance(0.1)
        r.measured_js()
    assert r.sim.q[3] == pytest.approx(m.q_max[3])
    # stop commanding: the watchdog stops it
    r.servo_jv(np.array([m.qd_max[0], 0, 0, 0, 0]))
    clk.advance(rig.cfg.robot.watchdog_s + 0.1)
    q1 = r.measured_js().position.copy()
    clk.advance(0.2)
    assert np.allclose(r.measured_js().position, q1, atol=1e-6)
    r.hold()
    r.disable()
    r.servo_jv(np.array([m.qd_max[0], 0, 0, 0, 0]))
    clk.advance(0.2)
    assert np.allclose(r.measured_js().position, q1, atol=1e-6)  # disabled: ignores commands
    assert r.operating_state() == OperatingState.DISABLED


def test_start_configuration_and_rcm(rig: Rig) -> None:
    r, clk = _robot(rig)
    tr = r.truth_at(0.0)
    assert tr.depth_below_ilm == pytest.approx(-1.5e-3, abs=0.1e-3)  # 1.5 mm above the retina
    assert r.model.rcm_error(r.start_q, r.p_rcm) < 1e-12
    assert np.linalg.norm(r.p_rcm - tr.tip_array) == pytest.approx(10e-3)
    from shared.twin.truth import microscope_label

    lab = microscope_label(rig, tr)
    assert lab.visible and np.linalg.norm(lab.tip_px - np.array([320, 240])) < 80  # roughly under the centre


def test_truth_round_trips_as_msgpack(rig: Rig) -> None:
    tr = rig.static_truth()
    d = tr.to_dict()
    back = ToolTruth.from_dict(msgpack.unpackb(msgpack.packb(d)))
    assert back == tr


def test_deterministic_by_seed(rig: Rig) -> None:
    def run(seed: int) -> tuple[np.ndarray, np.ndarray]:
        clk = SimClock()
        robot = SimRobot(clock=clk, rig=rig)
        robot.enable()
        cam = SimCamera(clock=clk, rig=rig, seed=seed, truth=robot.truth_at)
        sc = SimOCTScanner(clock=clk, rig=rig, seed=seed, truth=robot.truth_at)
        robot.servo_jv(np.array([2e-4, 0, -5e-4, 0, 0]))
        f = [cam.read().image for _ in range(2)][-1]
        b = [sc.acquire().image for _ in range(2)][-1]
        return f, b

    f1, b1 = run(5)
    f2, b2 = run(5)
    f3, b3 = run(6)
    assert np.array_equal(f1, f2) and np.array_equal(b1, b2)
    assert not np.array_equal(f1, f3) and not np.array_equal(b1, b3)


def test_camera_alone_and_runtime_optics_changes() -> None:
    cam = SimCamera(clock=SimClock(), eye="eye2", seed=1)  # no scanner, no robot
    from shared.twin.truth import microscope_label

    f0 = cam.read()
    u0 = microscope_label(cam.rig, cam.last_truth).tip_px
    cam.set_magnification(1.5)
    f1 = cam.read()
    u1 = microscope_label(cam.rig, cam.last_truth).tip_px
    centre = cam.rig.camera_pose().pp
    assert np.linalg.norm(u1 - centre) == pytest.approx(1.5 * np.linalg.norm(u0 - centre), rel=0.05)
    cam.set_microscope_offset(0.5e-3, 0.0)
    cam.read()
    u2 = microscope_label(cam.rig, cam.last_truth).tip_px
    assert np.linalg.norm(u2 - u1) == pytest.approx(0.5e-3 / (13.6e-6 / 1.5), rel=0.05)
    cam.set_closed_eye(True)
    f3 = cam.read()
    assert f3.image[5, 5].max() < 30  # outside the pupil
    assert not np.array_equal(f0.image, f1.image)
