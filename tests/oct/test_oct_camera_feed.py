"""The camera node (frames with capture stamps, reduced-rate JPEG preview) and the SIM_TRUTH feed."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.camera.node import CameraNode
from services.camera.settings import CameraSettings
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock
from shared.devices import CameraDriver, Frame
from shared.kinematics import RobotModel
from shared.preview import PreviewWorker, encode_jpeg
from shared.twin.feed import SimTruthFeed, TruthTracker, truth_message
from shared.twin.tool import ToolTruth


class CountingCamera(CameraDriver):
    def __init__(self) -> None:
        self.t = 1000.0
        self.closed = False

    def read(self) -> Frame:
        self.t += 1 / 30
        img = np.zeros((self.height, self.width, 3), np.uint8)
        img[100:200, 300:400] = (255, 0, 0)  # a red square, to check the colour order of the JPEG
        return Frame(image=img, capture_time=self.t, exposure_s=0.008)

    def close(self) -> None:
        self.closed = True


def test_camera_node_publishes_frames_with_capture_time():
    hub = LocalHub()
    bus, other = LocalBus("inference", hub), LocalBus("gateway", hub)  # hostable by any service
    frames = other.subscribe(tp.CAMERA_FRAME, latest_only=False)
    cam = CountingCamera()
    node = CameraNode(bus, CameraSettings(), cam)
    for _ in range(3):
        node.step()
    got = [frames.recv(0.1) for _ in range(3)]
    assert [f.header.capture_time for f in got] == pytest.approx([cam.t - 2 / 30, cam.t - 1 / 30, cam.t])
    assert got[0].header.stamp_time("camera:captured") == pytest.approx(got[0].header.capture_time)
    assert got[0].image.shape == (480, 640, 3) and got[0].exposure_s == 0.008
    assert bus.key(tp.CAMERA_FRAME).endswith("/camera/frame")
    node.close()
    assert cam.closed


def test_preview_is_rate_limited_and_jpeg_decodes():
    clock = SimClock(0.0)
    hub = LocalHub()
    bus, other = LocalBus("oct", hub), LocalBus("gateway", hub)
    got: list[m.JpegImage] = []
    other.subscribe(tp.CAMERA_PREVIEW, got.append)
    pw = PreviewWorker(bus, tp.CAMERA_PREVIEW, "microscope", rate_hz=10.0, quality=80, clock=clock)
    offered = 0
    for _ in range(300):  # 10 s of frames at 30 Hz
        before = pw.slot.drops
        pw.offer(np.zeros((48, 64, 3), np.uint8), m.Header(capture_time=clock.now()))
        if pw.slot.pop(0.0) is not None:
            offered += 1
        assert pw.slot.drops == before
        clock.advance(1 / 30)
    assert 95 <= offered <= 101  # ~10 Hz of a 30 Hz stream reach the encoder
    img = CountingCamera().read().image
    jpeg, w, h = encode_jpeg(img, 80, max_width=320)
    dec = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)  # BGR
    assert (w, h) == (320, 240) and dec.shape == (240, 320, 3)
    assert dec[75, 175, 2] > 200 and dec[75, 175, 0] < 60  # red stays red


def test_no_preview_is_encoded_while_nobody_subscribes():
    hub = LocalHub()
    bus, other = LocalBus("camera", hub), LocalBus("gateway", hub)
    pw = PreviewWorker(bus, tp.CAMERA_PREVIEW, "microscope", rate_hz=10.0, quality=80)
    pub = bus.publisher(tp.CAMERA_PREVIEW)
    img = CountingCamera().read().image
    assert not pw.publish(pub, img, m.Header(capture_time=1.0)) and (pw.published, pw.unwatched) == (0, 1)
    got: list[m.JpegImage] = []
    other.subscribe(tp.CAMERA_PREVIEW, got.append)
    assert pw.publish(pub, img, m.Header(capture_time=2.0)) and pw.published == 1
    assert len(got) == 1 and got[0].width == 640


def test_truth_tracker_extrapolates_with_velocity():
    model = RobotModel()
    tr = TruthTracker(model, max_extrapolation_s=0.1)
    q0 = np.array([0.0, 0.0, 0.0, 0.0, 0.0])
    qd = np.array([1e-3, -2e-3, 0.0, 0.0, 0.01])

    def truth(t):
        q = q0 + qd * t
        return ToolTruth(time=t, q=q.tolist(), tip=model.tip(q).tolist(), direction=model.needle_direction(q).tolist())

    assert tr.at(0.0) is None
    tr.push(truth(1.0))
    assert tr.at(1.05).tip == truth(1.0).tip  # one sample: no velocity yet
    tr.push(truth(1.02))
    ex = tr.at(1.05)
    assert np.allclose(ex.tip, truth(1.05).tip, atol=1e-9) and ex.time == pytest.approx(1.05)
    assert np.allclose(tr.at(5.0).q, truth(1.12).q)  # bounded by max_extrapolation_s
    assert tr.at(1.0).time == pytest.approx(1.02)  # never extrapolates backwards
    tr.push(truth(0.5))  # out of order: ignored
    assert tr.latest().time == pytest.approx(1.02)
    assert TruthTracker(model, extrapolate=False).at(1.0) is None


def test_sim_truth_feed_over_the_bus():
    hub = LocalHub()
    robot, oct_bus = LocalBus("robot", hub), LocalBus("oct", hub)
    feed = SimTruthFeed(oct_bus, extrapolate=False)
    assert feed.truth(0.0) is None
    t = ToolTruth(time=3.0, q=[0.001, 0, 0, 0, 0], tip=[0.001, 0.0, -0.03], indentation=2e-5, punctured=True)
    robot.publish(tp.SIM_TRUTH, truth_message(t))
    got = feed.truth(3.1)
    assert got.tip == t.tip and got.punctured and got.indentation == 2e-5
    feed.close()


def test_frames_carry_the_zoom_centre_measured_at_a_reported_zoom_step():
    from shared.twin.drivers import SimCamera

    hub = LocalHub()
    bus, other = LocalBus("camera", hub), LocalBus("inference", hub)
    frames = other.subscribe(tp.CAMERA_FRAME, latest_only=False)
    cam = SimCamera(clock=SimClock(0.0), seed=2, eye="eye2")
    node = CameraNode(bus, CameraSettings(), cam)
    for _ in range(3):
        node.step()
    before = [frames.recv(0.1) for _ in range(3)]
    assert all(f.zoom_centre_px.shape == (0,) and f.magnification == 1.0 for f in before)  # nothing measured yet
    cam.set_magnification(1.3)
    node.step()
    after = frames.recv(0.1)
    assert after.magnification == pytest.approx(1.3)
    assert np.linalg.norm(after.zoom_centre_px - cam.rig.camera_pose().pp) < 2.0
    node.close()
