"""The OCT follows a zoom the camera reports: scan planning in the calibration's image, geometry in today's."""

from __future__ import annotations

import numpy as np
from conftest import R_FAKE, T_FAKE, FakeScanner, SpotCamera

from services.oct.calibrate import central_points, sweep, sweep_and_fit
from services.oct.calibration import calibrate, voltage_grid
from services.oct.service import OctService
from services.oct.settings import CalibrationSettings, OctSettings
from shared import messages as m
from shared import zoom
from shared.bus import LocalBus, LocalHub
from shared.geometry import point_line_distance


def _service(tmp_path, magnification=None):
    V = voltage_grid(np.array([-2.0, -2.0]), np.array([2.0, 2.0]), 5)
    cal = calibrate(V, V @ R_FAKE.T + T_FAKE, "rig0", 0.0)
    if magnification is not None:
        cal.notes["magnification"] = magnification
    cal.save(tmp_path / "galvo.json")
    s = OctSettings(calibration={"path": str(tmp_path / "galvo.json"), "auto_calibrate": "never", "max_age_s": 1e12})
    hub = LocalHub()
    return OctService(LocalBus("oct", hub), s, scanner=FakeScanner()), LocalBus("inference", hub)


def _detect(svc, tip, base, mag):
    det = m.ToolDetection(tip_px=np.asarray(tip, float), base_px=np.asarray(base, float), confidence=0.95)
    det.visible, det.magnification = True, mag
    svc._on_detection(det)
    return svc.step()


def test_a_reported_zoom_keeps_the_scan_line_on_the_tip_in_todays_image(tmp_path):
    svc, _ = _service(tmp_path, magnification=1.0)
    tip, base = np.array([360.0, 250.0]), np.array([300.0, 290.0])
    b1 = _detect(svc, tip, base, 1.0)
    assert b1 is not None and point_line_distance(tip, b1.geometry.x0_px, b1.geometry.dx_px) < 0.5
    # Zoom in 1.3x: the same needle now appears 1.3x as far from the image centre.
    c = zoom.image_centre(640, 480)
    tip2, base2 = zoom.rescale(tip, 1.3, c), zoom.rescale(base, 1.3, c)
    b2 = _detect(svc, tip2, base2, 1.3)
    assert svc.zoom == 1.3
    g = b2.geometry
    assert point_line_distance(tip2, g.x0_px, g.dx_px) < 0.5  # published in today's image
    # ... and the beam goes where it went before the zoom: the needle did not move.
    np.testing.assert_allclose(g.v0, b1.geometry.v0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(g.dx_px), 1.3 * np.linalg.norm(b1.geometry.dx_px), rtol=1e-6)


def test_no_zoom_reported_changes_nothing(tmp_path):
    svc, _ = _service(tmp_path)
    tip, base = np.array([360.0, 250.0]), np.array([300.0, 290.0])
    b = _detect(svc, tip, base, 0.0)
    assert svc.zoom == 1.0
    np.testing.assert_allclose(b.geometry.x0_px, R_FAKE @ b.geometry.v0 + T_FAKE)


def test_a_calibration_at_another_zoom_is_followed_from_the_first_detection(tmp_path):
    svc, _ = _service(tmp_path, magnification=1.5)
    assert svc.planner.config.microscope_px_m == OctSettings().planner.config().microscope_px_m / 1.5
    _detect(svc, [330.0, 240.0], [300.0, 260.0], 1.0)
    assert svc.zoom == 1.0 / 1.5


def test_the_fit_leaves_out_spots_near_the_image_corners():
    sc = FakeScanner()
    cam = SpotCamera(sc, noise=2.0)
    grid = voltage_grid(np.array([-2.0, -2.0]), np.array([2.0, 2.0]), 5)
    res = sweep(sc, lambda after: cam.read().image, grid, lambda: 0.0, settle_frames=0, frames_per_point=1)
    centre = (np.asarray(res.image_size, float) - 1) / 2
    r = np.linalg.norm(res.points_px - centre, axis=1)
    keep, outer = central_points(res, float(np.median(r)))
    assert 6 <= keep.sum() < len(r) and len(outer) == len(r) - keep.sum()
    assert np.all(r[keep] <= np.median(r))
    keep_all, none = central_points(res, 1.0)  # fewer than 6 would remain: all are kept
    assert keep_all.all() and none == []
    cal = sweep_and_fit(
        sc,
        lambda after: cam.read().image,
        CalibrationSettings(settle_frames=0, frames_per_point=1, max_spot_radius_px=float(np.median(r))),
        "rig0",
    )
    assert cal.notes["outer_points"] and np.allclose(cal.R, R_FAKE, atol=0.3)


def _twin_sweep(mag, settings):
    from services.oct.calibrate import DeviceGrab
    from shared.clock import SimClock
    from shared.devices import make_camera, make_scanner
    from shared.twin.conditions import apply_overrides
    from shared.twin.config import load_twin_config
    from shared.twin.rig import Rig

    rig = Rig(apply_overrides(load_twin_config(), {"camera": {"magnification": mag}}), eye="eye1")
    clock = SimClock(0.0)
    out = rig.static_truth(rig.cfg.start_q_array() + np.array([0.0, 0.0, 0.02, 0.0, 0.0]))  # tool out of view
    cam = make_camera("sim", clock=clock, seed=0, eye="eye1", rig=rig, truth=lambda t: out)
    sc = make_scanner("sim", clock=clock, seed=1, eye="eye1", rig=rig, truth=lambda t: out)
    return sweep_and_fit(sc, DeviceGrab(cam), settings, "rig0", clock=clock.now)


def test_the_twin_calibrates_at_a_high_zoom_and_records_it():
    cal = _twin_sweep(1.3, CalibrationSettings())
    assert cal.max_px < 1.5 and cal.notes["outer_points"] and cal.magnification == 1.3
    # Without the radius the grid reaches the distorted corners: the fit still holds (spots the image edge cuts
    # off are left out), but the corners' distortion triples its worst residual.
    wide = _twin_sweep(1.3, CalibrationSettings(max_spot_radius_px=1e4))
    assert wide.residuals_px.size > cal.residuals_px.size and wide.max_px > 2 * cal.max_px


def test_an_absurd_magnification_is_ignored(tmp_path):
    svc, _ = _service(tmp_path, magnification=1.0)
    for mag in (1e6, -2.0, float("nan"), float("inf"), 1e-9):
        _detect(svc, [360.0, 250.0], [300.0, 290.0], mag)
        assert svc.zoom == 1.0
