"""The zoom estimated from the twin's microscope images, for cameras that do not report it, and the
zoom's centre measured at the steps a camera reports."""

from __future__ import annotations

import numpy as np
import pytest

from services.camera.zoom_centre import ZoomCentre
from services.camera.zoom_estimate import ZoomEstimator
from shared import zoom
from shared.twin.microscope import MicroscopeRenderer
from shared.twin.rig import Rig


@pytest.mark.parametrize("eye,factor", [("eye2", 1.2), ("eye3", 0.85), ("seed:500777", 1.35)])
def test_a_zoom_step_is_found_and_small_changes_are_not(eye, factor):
    rig = Rig(eye=eye)
    ren = MicroscopeRenderer(rig, 1)
    rng = np.random.default_rng(0)
    est = ZoomEstimator()
    t = 0.0
    for _ in range(5):  # steady: no change reported
        t += 0.2
        assert est.update(ren.render(rig.static_truth(None, t), t, rng), t) == 1.0
    rig.set_magnification(factor)
    for _ in range(3):
        t += 0.2
        mag = est.update(ren.render(rig.static_truth(None, t), t, rng), t)
    assert mag == pytest.approx(factor, rel=0.01) and est.changes == 1
    for _ in range(3):  # and it stays there
        t += 0.2
        assert est.update(ren.render(rig.static_truth(None, t), t, rng), t) == mag


@pytest.mark.parametrize("eye,factor", [("eye1", 0.75), ("eye3", 1.35), ("eye2", 1.2)])
def test_the_zoom_centre_is_measured_at_a_reported_step_while_the_eye_breathes(eye, factor):
    rig = Rig(eye=eye)
    rig.eye.set_breathing(0.0, 80e-6, 0.5)
    ren = MicroscopeRenderer(rig, 1)
    rng = np.random.default_rng(0)
    zc = ZoomCentre()
    pp = rig.camera_pose().pp
    assert np.linalg.norm(pp - zoom.image_centre(640, 480)) == pytest.approx(5.0)  # the twin's principal point
    t = 1.0
    for mag in (1.0, 1.01, 1.01):  # a 1 % step: too small to tell anything
        rig.set_magnification(mag)
        t += 1 / 30
        zc.observe(ren.render(rig.static_truth(None, t), t, rng), mag)
    assert zc.centre_px is None
    rig.set_magnification(factor * 1.01)
    t += 1 / 30
    zc.observe(ren.render(rig.static_truth(None, t), t, rng), factor * 1.01)
    # over 5 eyes and 4 steps: median 1.0 px, worst 2.5 px from the principal point (the image centre: 5 px)
    assert zc.measurements == 1 and np.linalg.norm(zc.centre_px - pp) < 2.0


def test_no_centre_without_a_reported_zoom():
    rig = Rig(eye="eye2")
    ren = MicroscopeRenderer(rig, 1)
    rng = np.random.default_rng(0)
    zc = ZoomCentre()
    zc.observe(ren.render(rig.static_truth(None, 0.0), 0.0, rng), None)
    rig.set_magnification(1.3)
    zc.observe(ren.render(rig.static_truth(None, 0.033), 0.033, rng), None)
    assert zc.centre_px is None and zc.measurements == 0
