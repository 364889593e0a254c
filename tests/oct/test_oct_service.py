"""The OCT service shell on the in-process bus with test-double devices, and the galvo sweep."""

from __future__ import annotations

import threading
import time
from typing import cast

import numpy as np
import pytest
from conftest import R_FAKE, T_FAKE, FakeScanner, SpotCamera

from services.oct.calibrate import sweep, sweep_and_fit
from services.oct.calibration import CalibrationError, Spot, calibrate, find_spot, voltage_grid
from services.oct.service import OctService
from services.oct.settings import CalibrationSettings, OctSettings
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.devices import RawBScan
from shared.geometry import point_line_distance

FAST = CalibrationSettings(settle_frames=0, frames_per_point=1)


def _grab(cam):
    return lambda after: cam.read().image


@pytest.mark.parametrize("sigma,amplitude", [(1.8, 120.0), (4.5, 600.0)])
def test_find_spot_subpixel_and_rejects_noise(sigma, amplitude):
    sc = FakeScanner()
    cam = SpotCamera(sc, noise=5.0, sigma_px=sigma, amplitude=amplitude)
    sc.set_viewing_card(True)
    errs = []
    for v in voltage_grid(np.array([-2.0, -2.0]), np.array([2.0, 2.0]), 4):
        sc.point_beam(v)
        spot = find_spot(cam.read().image)
        assert spot is not None
        errs.append(np.linalg.norm(spot.x_px - cam.spot_px()))
    assert max(errs) < 0.3
    sc.set_viewing_card(False)
    assert find_spot(cam.read().image) is None  # noise and uneven illumination only


def _gaussian_spot(centre, sigma=1.8, size=(480, 640)):
    vv, uu = np.mgrid[0 : size[0], 0 : size[1]].astype(np.float32)
    img = 120.0 + 120.0 * np.exp(-((uu - centre[0]) ** 2 + (vv - centre[1]) ** 2) / (2 * sigma**2))
    return np.repeat(img[..., None], 3, axis=2).astype(np.uint8)


@pytest.mark.parametrize("centre", [(320.0, 0.8), (0.6, 200.0), (639.2, 100.0), (300.0, 479.0)])
def test_find_spot_flags_a_spot_cut_off_by_the_image_edge(centre):
    spot = find_spot(_gaussian_spot(centre))
    assert spot is not None and spot.clipped
    assert not cast(Spot, find_spot(_gaussian_spot((centre[0] * 0.5 + 160, centre[1] * 0.5 + 120)))).clipped


def test_sweep_leaves_out_spots_cut_off_by_the_image_edge():
    """A grid whose corner parks the spot on the image edge: the sweep drops that point (its centroid is
    pulled inward) instead of letting it fail the fit."""

    class EdgeCamera(SpotCamera):
        def spot_px(self) -> np.ndarray:
            return np.array([0.7, 0.0]) if np.allclose(self.scanner.beam, [2.0, 2.0]) else super().spot_px()

    sc = FakeScanner()
    res = sweep(
        sc,
        _grab(EdgeCamera(sc, noise=4.0)),
        voltage_grid(np.array([-2.0, -2.0]), np.array([2.0, 2.0]), 5, margin=0.0),
        time.time,
        settle_frames=0,
        frames_per_point=1,
    )
    assert res.missing == [[2.0, 2.0]] and len(res.voltages) == 24


def test_sweep_and_fit_recovers_the_galvo_map():
    sc = FakeScanner()
    cal = sweep_and_fit(sc, _grab(SpotCamera(sc, noise=4.0)), FAST, "rig0")
    assert np.allclose(cal.R, R_FAKE, atol=0.3) and np.allclose(cal.T, T_FAKE, atol=0.3)
    assert cal.rms_px < 0.3 and cal.residuals_px.size == 25
    assert not sc.viewing_card  # card taken out again


def test_sweep_refuses_when_spot_is_not_visible():
    sc = FakeScanner()
    cam = SpotCamera(sc)
    cam.scanner = FakeScanner()  # the camera looks at another scanner: the card never shows a spot
    with pytest.raises(CalibrationError, match="viewing card"):
        sweep_and_fit(sc, _grab(cam), FAST, "rig0")


def _settings(tmp_path, **kw) -> OctSettings:
    return OctSettings(
        calibration={"path": str(tmp_path / "galvo.json"), "auto_calibrate": "never", "publish_period_s": 0.05}, **kw
    )


def _write_cal(tmp_path, rig="rig0", created=None):
    V = voltage_grid(np.array([-2.0, -2.0]), np.array([2.0, 2.0]), 5)
    calibrate(V, V @ R_FAKE.T + T_FAKE, rig, time.time() if created is None else created).save(tmp_path / "galvo.json")


@pytest.fixture()
def running():
    started = []

    def start(svc):
        stop = threading.Event()
        svc.start(stop)
        started.append((svc, stop))
        return svc

    yield start
    for svc, stop in started:
        stop.set()
        svc.close()


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(0.01)
    return pred()


def test_tracking_bscans_follow_detections(tmp_path, running):
    _write_cal(tmp_path)
    hub = LocalHub()
    bus, other = LocalBus("oct", hub), LocalBus("inference", hub)
    got: list[m.BScan] = []
    other.subscribe(tp.BSCAN, got.append)
    cals = other.subscribe(tp.CALIBRATION)
    svc = running(OctService(bus, _settings(tmp_path), scanner=FakeScanner()))
    assert svc.assessment.status == "ok"
    assert _wait(lambda: cals.recv(0.5)).status == "ok"
    tip, base = np.array([350.0, 260.0]), np.array([310.0, 290.0])
    for k in range(5):
        det = m.ToolDetection(tip_px=tip + k, base_px=base + k, confidence=0.95, visible=True)
        det.header.capture_time = time.time() - 0.01
        other.publish(tp.TOOL_DETECTION, det)
        time.sleep(0.02)
    last_tip = tip + 4
    b = _wait(
        lambda: next(
            (
                x
                for x in reversed(got)
                if x.geometry.tracking and point_line_distance(last_tip, x.geometry.x0_px, x.geometry.dx_px) < 0.5
            ),
            None,
        )
    )
    assert b is not None, "no tracking B-scan through the last detected tip"
    g = b.geometry
    assert not g.stale and g.end_time >= g.start_time and g.aline_spacing_m == 5.3e-6
    assert np.allclose(g.x0_px, R_FAKE @ g.v0 + T_FAKE) and np.allclose(g.dx_px, R_FAKE @ g.dv)
    stages = [s for s, _ in b.header.stamps]
    assert "oct:scan_from_detection" in stages and "oct:acquired" in stages and "inference:tool:pub" in stages
    assert b.header.stamp_time("oct:acquired") == pytest.approx(g.end_time)
    # Detections stop: the scan is held, flagged stale.
    late = _wait(lambda: next((x for x in reversed(got) if x.geometry.stale), None))
    assert late is not None, "no stale B-scan after the detections stopped"
    lg = late.geometry
    assert lg.stale and not lg.tracking
    # Held where the needle was last seen (no extrapolation into the unknown), same axis.
    assert point_line_distance(last_tip, lg.x0_px, lg.dx_px) < 0.5 and np.allclose(lg.dv, g.dv, atol=1e-6)


def test_missing_calibration_reports_and_does_not_track(tmp_path, running):
    hub = LocalHub()
    bus, other = LocalBus("oct", hub), LocalBus("gateway", hub)
    cals = other.subscribe(tp.CALIBRATION)
    got: list[m.BScan] = []
    other.subscribe(tp.BSCAN, got.append)
    vols: list[m.CScan] = []
    other.subscribe(tp.CSCAN, vols.append)
    sc = FakeScanner()
    svc = running(OctService(bus, _settings(tmp_path), scanner=sc))
    c = _wait(lambda: cals.recv(0.5))
    assert c.status == "missing" and "eyesurg calibrate galvo" in c.message
    other.publish(
        tp.TOOL_DETECTION,
        m.ToolDetection(
            tip_px=np.array([400.0, 100.0]), base_px=np.array([350.0, 120.0]), confidence=1.0, visible=True
        ),
    )
    other.publish(tp.VOLUME_REQUEST, m.VolumeRequest(n_slices=3, request_id="v1"))
    assert _wait(lambda: len(got) > 10)
    assert not any(b.geometry.tracking for b in got) and np.all(got[-1].geometry.dx_px == 0)
    assert np.allclose(sc.commands[-1].v0, 0.0)  # the fixed scan, not the detection
    assert svc.counts["volume_rejected"] == 1 and not vols
    # A calibration appearing on disk is picked up while running.
    _write_cal(tmp_path)
    assert _wait(lambda: svc.assessment.status == "ok")


def test_stale_calibration_other_rig_is_not_used(tmp_path, running):
    _write_cal(tmp_path, rig="rig9")
    svc = OctService(LocalBus("oct", LocalHub()), _settings(tmp_path), scanner=FakeScanner())
    assert svc.assessment.status == "stale" and svc.planner is None
    _write_cal(tmp_path, created=time.time() - 30 * 24 * 3600)
    svc2 = OctService(LocalBus("oct", LocalHub()), _settings(tmp_path), scanner=FakeScanner())
    assert svc2.assessment.status == "stale" and "old" in svc2.assessment.message


def test_volume_is_published_while_tracking_continues(tmp_path, running):
    _write_cal(tmp_path)
    hub = LocalHub()
    bus, other = LocalBus("oct", hub), LocalBus("robot", hub)
    got: list[m.BScan] = []
    other.subscribe(tp.BSCAN, got.append)
    vols: list[m.CScan] = []
    other.subscribe(tp.CSCAN, vols.append)
    running(OctService(bus, _settings(tmp_path), scanner=FakeScanner()))
    tip, base = np.array([330.0, 250.0]), np.array([290.0, 280.0])
    stop = threading.Event()

    def detect():
        while not stop.is_set():
            other.publish(tp.TOOL_DETECTION, m.ToolDetection(tip_px=tip, base_px=base, confidence=0.9, visible=True))
            time.sleep(0.03)

    th = threading.Thread(target=detect, daemon=True)
    th.start()
    try:
        assert _wait(lambda: any(b.geometry.tracking for b in got))
        n_before = len(got)
        other.publish(tp.VOLUME_REQUEST, m.VolumeRequest(n_slices=9, slice_spacing_m=13.6e-6, request_id="after-1"))
        v = _wait(lambda: vols[0] if vols else None)
    finally:
        stop.set()
        th.join()
    assert v is not None and v.request_id == "after-1" and v.volume.shape == (9, 32, 512)
    offs = [g.slice_offset_m for g in v.geometries]
    assert np.allclose(np.diff(offs), 13.6e-6) and offs[4] == pytest.approx(0.0)
    centre = v.geometries[4]
    assert point_line_distance(tip, centre.x0_px, centre.dx_px) < 0.5  # centred on the tool
    # Slices are parallel to the axis, 1 px (13.6 um) apart in the microscope image.
    d = v.geometries[5].x0_px - centre.x0_px
    assert np.linalg.norm(d) == pytest.approx(1.0) and abs(np.dot(d, centre.dx_px)) < 1e-6
    assert len(got) - n_before >= 9  # tracking B-scans kept coming while the volume was acquired


def test_tip_height_for_the_parallax_correction_comes_from_the_ilm_under_the_tip():
    from services.oct.service import _tip_height_m

    ilm = np.full(512, 700.0, np.float32)
    valid = np.ones(512, bool)
    valid[250:400] = False  # shadowed from the tip back: fitted from the columns before it
    p = m.BScanPerception(
        tip_px=np.array([256.0, 100.0]),
        base_px=np.array([300.0, 60.0]),
        tool_confidence=0.9,
        tool_visible=True,
        ilm_row=ilm,
        rpe_row=ilm + 80,
        layer_valid=valid,
    )
    assert _tip_height_m(p) == pytest.approx(600 * p.geometry.depth_spacing_m)
    assert (
        _tip_height_m(
            m.BScanPerception(
                tip_px=np.array([256.0, 100.0]), tool_visible=False, ilm_row=ilm, rpe_row=ilm + 80, layer_valid=valid
            )
        )
        is None
    )
    valid[:] = False
    assert (
        _tip_height_m(
            m.BScanPerception(
                tip_px=np.array([256.0, 100.0]), tool_visible=True, ilm_row=ilm, rpe_row=ilm + 80, layer_valid=valid
            )
        )
        is None
    )


def test_tip_position_along_the_line_for_the_plane_search():
    from services.oct.service import _tip_along_m

    g = m.ScanGeometry(n_alines=512, aline_spacing_m=5.3e-6)
    p = m.BScanPerception(tip_px=np.array([245.5, 300.0]), tool_visible=True, geometry=g)
    assert _tip_along_m(p) == pytest.approx(-10 * 5.3e-6)  # 10 A-lines before the centre (255.5)
    assert _tip_along_m(m.BScanPerception(tip_px=np.array([245.5, 300.0]), tool_visible=False, geometry=g)) is None


class _NeedleBesideTheLine(FakeScanner):
    """A retina band in every B-scan, and the shadow of a needle lying along image x at ``needle_y_px``:
    a scan across it (along image y) shows the shadow where its beam passes that line."""

    def __init__(self, needle_y_px: float) -> None:
        super().__init__(depth=256)
        self.needle_y_px = needle_y_px

    def acquire(self) -> RawBScan:
        raw = super().acquire()
        n = raw.image.shape[1]
        tc = -1.0 + (2.0 * np.arange(n) + 1.0) / n
        px = (raw.v0[None, :] + tc[:, None] * raw.dv[None, :]) @ R_FAKE.T + T_FAKE
        img = raw.image.copy()
        img[150:200, :] = 120
        img[150:200, np.abs(px[:, 1] - self.needle_y_px) < 2.0] = 10
        return RawBScan(img, raw.start_time, raw.end_time, raw.v0, raw.dv, raw.aline_spacing, raw.depth_spacing)


def test_bscans_that_keep_missing_send_a_cross_scan_that_moves_the_plane_onto_the_needle(tmp_path):
    """The microscope's tip lies 8 px (109 µm) beside the needle, beyond the plane search's grid: after six
    B-scans missed it, the service scans across the needle, finds its shadow and plans the line there."""
    _write_cal(tmp_path)
    hub = LocalHub()
    svc = OctService(LocalBus("oct", hub), _settings(tmp_path), scanner=_NeedleBesideTheLine(268.0))
    try:
        tip, base = np.array([350.0, 260.0]), np.array([300.0, 260.0])  # the axis along image x
        det = m.ToolDetection(tip_px=tip, base_px=base, confidence=0.95, visible=True)
        det.header.capture_time = time.time()
        svc._on_detection(det)
        planner = svc.planner
        assert planner is not None
        for _ in range(planner.config.cross_scan_after_misses):
            now = svc.clock.now() + 1e-3
            planner.observe(scan_start=now, tip_found=False, confidence=0.0, tracking=True, now=now)
        assert svc.step() is None  # the cross-scan: not published
        assert planner.cross.n_scans == 1 and planner.cross.n_found == 1
        px_m = planner.config.microscope_px_m
        assert abs(planner.plane_offset_m) == pytest.approx(8.0 * px_m, abs=0.5 * px_m)
        line = svc.step()
        assert line is not None and line.geometry.tracking
        g = line.geometry
        assert point_line_distance(np.array([350.0, 268.0]), g.x0_px, g.dx_px) < 0.5  # on the needle
    finally:
        svc.close()
