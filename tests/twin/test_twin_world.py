"""The eye and the needle: indentation then puncture, breathing motion, scan alignment, distinct eyes."""

from __future__ import annotations

import numpy as np
import pytest

from shared.clock import SimClock
from shared.twin.bscan import BScanRenderer, bscan_geometry
from shared.twin.config import list_eyes, load_eye_params, training_eyes, trial_eyes
from shared.twin.drivers import SimRobot
from shared.twin.microscope import MicroscopeAppearance, MicroscopeRenderer
from shared.twin.rig import Rig
from shared.twin.truth import bscan_label, microscope_label

from .conftest import aligned_scan, q_at_height


def _lower_along_needle(rig: Rig, speed: float, t_end: float) -> list:
    """Insert along the needle axis from 30 um above the ILM, recording truth every 10 ms."""
    clk = SimClock()
    q = q_at_height(rig, 30e-6)
    r = SimRobot(clock=clk, rig=rig, q0=q, enabled=True)
    d = rig.model.needle_direction(q)
    out = []
    while clk.now() < t_end:
        qd = rig.model.joint_velocities(speed * d, np.zeros(3), r.measured_js().position)
        r.servo_jv(qd)
        clk.advance(0.01)
        out.append(r.truth_at(clk.now()))
    return out


def test_indentation_then_puncture(rig: Rig) -> None:
    thr = rig.eye.params.puncture_threshold_m
    hist = _lower_along_needle(rig, 0.2e-3, 2.0)
    ind = np.array([h.indentation for h in hist])
    pun = np.array([h.punctured for h in hist])
    depth = np.array([h.depth_below_ilm for h in hist])
    assert pun[-1] and not pun[0]
    k = int(np.argmax(pun))
    # before puncture the retina follows the tip; the dimple grows up to the threshold
    pre = (depth > 0) & ~pun
    assert np.allclose(ind[pre], depth[pre], atol=1e-9)
    assert ind[k - 1] > 0.8 * thr
    # after puncture it relaxes and the tip is inside the tissue
    assert ind[k] < 0.5 * thr
    assert hist[-1].depth_in_tissue > 0
    # indentation is visible in the B-scan: the ILM under the tip moves down by the dimple depth
    tr_ind = hist[k - 1]
    v0, dv = aligned_scan(rig, tr_ind)
    lab = bscan_label(rig, tr_ind, v0, dv, 512, tr_ind.time)
    flat = rig.static_truth(np.asarray(tr_ind.q), tr_ind.time)
    flat.indentation = 0.0
    lab0 = bscan_label(rig, flat, v0, dv, 512, tr_ind.time)
    c = int(round(lab.tip_px[0]))
    drop_um = (lab.ilm_row[c] - lab0.ilm_row[c]) * 2.6
    assert drop_um == pytest.approx(tr_ind.indentation * 1e6, rel=0.1)
    # and the tip sits on the indented ILM (within the cap's few pixels)
    assert abs(lab.tip_px[1] - lab.ilm_row[c]) < 4


def test_withdrawal_leaves_the_tissue(rig: Rig) -> None:
    hist = _lower_along_needle(rig, 0.2e-3, 1.6)
    assert hist[-1].punctured
    clk = SimClock(hist[-1].time)
    r = SimRobot(clock=clk, rig=rig, q0=np.asarray(hist[-1].q), enabled=True)
    r.sim.tissue = type(r.sim.tissue)(hist[-1].indentation, True, tuple(hist[-1].contact_xy))
    d = rig.model.needle_direction(np.asarray(hist[-1].q))
    for _ in range(150):
        r.servo_jv(rig.model.joint_velocities(-0.3e-3 * d, np.zeros(3), r.measured_js().position))
        clk.advance(0.01)
    assert not r.truth_at(clk.now()).punctured


def test_breathing_moves_the_retina(rig: Rig) -> None:
    eye = rig.eye
    ts = np.linspace(0.0, 8.0, 161)
    z = np.array([eye.offset(t)[2] for t in ts])
    assert 0.2 <= eye.breath_hz <= 0.3
    assert z.max() - z.min() > 30e-6  # tens of um peak to peak
    spec = np.abs(np.fft.rfft(z - z.mean()))
    f = np.fft.rfftfreq(len(z), ts[1] - ts[0])
    assert 0.1 < f[np.argmax(spec)] < 0.4
    # the B-scan sees it with the robot still
    tr = rig.static_truth(q_at_height(rig, 0.5e-3))
    v0, dv = aligned_scan(rig, tr)
    rows = [bscan_label(rig, tr, v0, dv, 512, t).ilm_row[100] for t in (0.0, 1.0, 2.0, 3.0)]
    assert np.ptp(rows) > 5.0
    # slow drift: over a minute the eye wanders by more than the needle's radius
    far = np.array([eye.offset(t)[:2] for t in np.linspace(0, 60, 61)])
    assert np.max(np.linalg.norm(far - far[0], axis=1)) > 50e-6


def test_misaligned_scan_misses_the_needle(rig: Rig) -> None:
    tr = rig.static_truth(q_at_height(rig, 0.3e-3))
    v0, dv = aligned_scan(rig, tr)
    geo = bscan_geometry(rig, v0, dv, 512, 0.0, tr)
    assert np.isfinite(geo.needle_row).sum() > 100
    assert bscan_label(rig, tr, v0, dv, 512, 0.0).visible
    # parallel but 0.5 mm to the side, and perpendicular 0.5 mm in front of the tip: both miss
    R, T = rig.galvo_RT()
    pose = rig.camera_pose()
    X0 = pose.project(tr.tip_array)
    dX = R @ dv
    along = dX / np.linalg.norm(dX)  # towards the handle
    side = np.array([-along[1], along[0]])
    off = 0.5e-3 / 13.6e-6
    v_off = np.linalg.solve(R, X0 + side * off - T)
    geo2 = bscan_geometry(rig, v_off, dv, 512, 0.0, tr)
    lab2 = bscan_label(rig, tr, v_off, dv, 512, 0.0)
    assert not lab2.visible
    assert np.isfinite(geo2.needle_row).sum() == 0
    v_fr = np.linalg.solve(R, X0 - along * off - T)
    dv_fr = np.linalg.solve(R, side * np.linalg.norm(dX))
    assert np.isfinite(bscan_geometry(rig, v_fr, dv_fr, 512, 0.0, tr).needle_row).sum() == 0
    assert not bscan_label(rig, tr, v_fr, dv_fr, 512, 0.0).visible
    img = BScanRenderer(rig).render(geo2, np.random.default_rng(0))
    assert (img[: int(np.nanmin(lab2.ilm_row)) - 20] >= 250).mean() < 1e-3  # no needle reflection
    # a small lateral offset (40 um, wider than the tip) loses the tip but keeps part of the shaft
    v_s = np.linalg.solve(R, X0 + side * (40e-6 / 13.6e-6) - T)
    lab3 = bscan_label(rig, tr, v_s, dv, 512, 0.0)
    assert not lab3.visible


def test_thresholding_does_not_segment_the_needle(rig: Rig) -> None:
    tr = rig.static_truth(q_at_height(rig, 0.3e-3))
    m = MicroscopeRenderer(rig, seed=4)
    rng = np.random.default_rng(0)
    img = m.render(tr, 0.0, rng)
    clean = MicroscopeAppearance(noise_sigma=0.0, specular=0.0)
    mask = np.abs(m.render(tr, 0.0, rng, clean).astype(int) - m.render(None, 0.0, rng, clean).astype(int)).sum(2) > 30
    assert mask.sum() > 500
    gray = img.astype(np.float32).mean(axis=2)
    best = 0.0
    for thr in range(10, 250, 5):
        for seg in (gray < thr, gray > thr):
            iou = (seg & mask).sum() / max((seg | mask).sum(), 1)
            best = max(best, iou)
    assert best < 0.5, best


def test_eyes_are_distinct_and_named() -> None:
    names = list_eyes()
    assert set(trial_eyes()) <= set(names)
    train = training_eyes()
    assert len(train) >= 6 and not set(train) & set(trial_eyes())
    eyes = [load_eye_params(n) for n in ("eye1", "eye2", "eye3")]
    assert len({e.seed for e in eyes}) == 3
    assert len({round(e.radius_m, 6) for e in eyes}) == 3
    assert len({tuple(np.round(e.apex_offset_m, 6)) for e in eyes}) == 3
    rigs = [Rig(eye=n) for n in ("eye1", "eye2", "eye3")]
    th = [r.eye.thickness(np.array([0.0, 1e-3]), np.array([0.0, -1e-3])) for r in rigs]
    assert all(np.all((t > 120e-6) & (t < 300e-6)) for t in th)
    assert not np.allclose(th[0], th[1]) and not np.allclose(th[1], th[2])
    with pytest.raises(KeyError):
        load_eye_params("no-such-eye")
    # every eye starts with the tip 1.5 mm above its retina, in view
    for r in rigs:
        tr = r.static_truth()
        assert tr.depth_below_ilm == pytest.approx(-1.5e-3, abs=0.1e-3)
        assert microscope_label(r, tr).visible
