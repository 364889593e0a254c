"""Geometry: labels agree with rendered pixels and with first-principles geometry in both views."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

from shared.twin.bscan import BScanRenderer, bscan_geometry
from shared.twin.config import load_twin_config
from shared.twin.microscope import MicroscopeAppearance, MicroscopeRenderer
from shared.twin.rig import Rig
from shared.twin.truth import bscan_label, microscope_label, scan_coordinates

from .conftest import aligned_scan, q_at_height

CLEAN = MicroscopeAppearance(noise_sigma=0.0, specular=0.0, shadow_strength=0.0)


def test_microscope_tip_label_matches_rendered_needle(rig: Rig) -> None:
    q = q_at_height(rig, 20e-6)  # near the focal plane: tip in focus
    truth = rig.static_truth(q)
    lab = microscope_label(rig, truth)
    assert lab.visible
    m = MicroscopeRenderer(rig)
    rng = np.random.default_rng(0)
    with_needle = m.render(truth, 0.0, rng, CLEAN).astype(np.float32)
    without = m.render(None, 0.0, rng, CLEAN).astype(np.float32)
    body = with_needle - without
    # needle coverage along the projected axis: the needle colour differs strongly from the fundus here
    axis = (lab.base_px - lab.tip_px) / np.linalg.norm(lab.base_px - lab.tip_px)
    s = np.arange(-6.0, 12.0, 0.05)
    pts = lab.tip_px[None, :] + s[:, None] * axis[None, :]
    diff = np.abs(body).sum(axis=2)
    prof = map_coordinates(diff, [pts[:, 1], pts[:, 0]], order=1)
    inside = prof[(s > 4) & (s < 10)].mean()
    assert inside > 60.0  # the needle is drawn there
    crossing = s[np.argmax(prof > 0.5 * inside)]
    # the silhouette ends at the apex (its cap reaches at most r_tip (1 - sin) ~ 0.4 px beyond it)
    assert abs(crossing) <= 0.5, crossing


def test_microscope_projection_matches_pinhole_model() -> None:
    cfg = load_twin_config()
    cfg.camera.k1 = 0.0
    cfg.camera.k2 = 0.0
    rig = Rig(cfg, "eye2")
    pose = rig.camera_pose()
    P = rig.cfg.start_tip() + np.array([1e-3, -0.5e-3, -1e-3])
    # first principles: camera axes from yaw and tilt, pinhole at the working distance
    c = cfg.camera
    pc = (P - pose.C) @ pose.Rwc
    u = pose.pp + (c.working_distance_m / c.pixel_size_m) * pc[:2] / pc[2]
    assert np.allclose(pose.project(P), u, atol=1e-9)
    # the image axes are rotated against the robot's: moving +X is not along +u
    d = pose.project(P + np.array([1e-4, 0, 0])) - pose.project(P)
    ang = np.degrees(np.arctan2(d[1], d[0]))
    assert abs(ang) > 10.0
    # and the optical axis is tilted: lowering the needle moves it in the image
    dz = pose.project(P - np.array([0, 0, 1e-3])) - pose.project(P)
    assert np.linalg.norm(dz) > 2.0


def test_bscan_tip_label_matches_scan_geometry_and_image(rig: Rig) -> None:
    truth = rig.static_truth(q_at_height(rig, 0.4e-3))
    v0, dv = aligned_scan(rig, truth)
    lab = bscan_label(rig, truth, v0, dv, 512, 0.0)
    assert lab.visible
    geo = bscan_geometry(rig, v0, dv, 512, 0.0, truth)
    # column: where the beam passes the tip (interpolated between A-lines)
    pose = rig.camera_pose()
    rel = truth.tip_array - pose.F
    ab_tip = np.array([rel @ pose.Rwc[:, 0], rel @ pose.Rwc[:, 1]])
    dist = np.linalg.norm(geo.ab - ab_tip, axis=1)
    c = int(np.argmin(dist))
    seg = geo.ab[c + 1] - geo.ab[c]
    frac = float((ab_tip - geo.ab[c]) @ seg / (seg @ seg))
    assert abs((c + frac) - lab.tip_px[0]) < 0.5
    # row: depth of the tip along the beam from that A-line's zero-delay point
    row = float((truth.tip_array - geo.origins[c]) @ geo.beam) / rig.cfg.oct.depth_spacing_m
    assert abs(row - lab.tip_px[1]) < 0.5
    # image: the bright needle reflection ends at the labelled tip
    img = BScanRenderer(rig).render(geo, np.random.default_rng(1))
    hits = np.nonzero(np.isfinite(geo.needle_row))[0]
    tip_side = hits[np.argmin(np.abs(hits - lab.tip_px[0]))]
    assert abs(tip_side - lab.tip_px[0]) <= 1.5
    col = int(round(lab.tip_px[0]))
    r = int(round(lab.tip_px[1]))
    patch = img[r - 14 : r + 4, col - 2 : col + 3]
    assert patch.max() >= 230  # saturating coating reflection just above the apex
    # base: 100 px along the needle towards the handle (the handle rises: smaller rows)
    assert np.isclose(np.linalg.norm(lab.base_px - lab.tip_px), 100.0)
    assert lab.base_px[1] < lab.tip_px[1]


def test_a_plane_grazing_the_tip_does_not_count_as_seeing_it(rig: Rig) -> None:
    """Within the in-plane tolerance of the tip but beside its axis, the plane cuts the tapered needle only
    behind the tip: the drawn needle ends short of the tip's column and the label says not visible."""
    truth = rig.static_truth(q_at_height(rig, 0.4e-3))
    v0, dv = aligned_scan(rig, truth)
    pose = rig.camera_pose()
    px = rig.cfg.camera.pixel_size_m / pose.mag
    R, _ = rig.galvo_RT()
    d = R @ dv
    side = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    tol, gap_tol = rig.cfg.oct.in_plane_tol_m, rig.cfg.oct.tip_visible_gap_m
    on = bscan_label(rig, truth, v0, dv, 512, 0.0)
    assert on.visible and on.tip_gap_m <= 6e-6
    graze = bscan_label(rig, truth, v0 + np.linalg.solve(R, side * 20e-6 / px), dv, 512, 0.0)
    assert graze.plane_distance_m <= tol  # the plane distance alone would call this visible
    assert graze.tip_gap_m > gap_tol and not graze.visible


def test_layer_rows_are_depth_over_spacing(rig: Rig) -> None:
    truth = rig.static_truth(q_at_height(rig, 1.5e-3, dx=2e-3))  # needle away from the scan
    v0 = np.array([0.3, -0.2])
    dv = np.array([1.2, 0.5])
    lab = bscan_label(rig, truth, v0, dv, 512, 0.0)
    geo = bscan_geometry(rig, v0, dv, 512, 0.0, truth)
    dz = rig.cfg.oct.depth_spacing_m
    assert abs(dz - 2.6e-6) < 1e-12
    origin = rig.eye.origin(0.0)
    for c in (0, 100, 255, 400, 511):
        p_ilm = geo.origins[c] + lab.ilm_row[c] * dz * geo.beam - origin
        p_rpe = geo.origins[c] + lab.rpe_row[c] * dz * geo.beam - origin
        assert abs(p_ilm[2] - rig.eye.ilm_height(p_ilm[0], p_ilm[1])) < 0.3e-6
        assert abs(p_rpe[2] - rig.eye.rpe_height(p_rpe[0], p_rpe[1])) < 0.3e-6
        th = rig.eye.thickness(p_ilm[0], p_ilm[1])
        assert 0.9 * th < (lab.rpe_row[c] - lab.ilm_row[c]) * dz < 1.15 * th
    # the image shows the ILM where the label says: first strong rise of each column
    img = BScanRenderer(rig).render(geo, np.random.default_rng(2)).astype(np.float32)
    from scipy.ndimage import uniform_filter

    sm = uniform_filter(img, size=(3, 9))
    errs = []
    free = [c for c in range(20, 500, 10) if not lab.shadow[max(c - 5, 0) : c + 6].any()]
    assert len(free) > 15
    for c in free:
        col = sm[:, c]
        above = np.nonzero(col > 95.0)[0]
        errs.append(above[0] - lab.ilm_row[c])
    assert np.median(np.abs(errs)) < 2.0, errs
    # and the brightest band just below the RPE top
    for c in free[::3]:
        r = int(np.argmax(sm[:, c]))
        assert lab.rpe_row[c] - 3 <= r <= lab.rpe_row[c] + 14 or lab.ilm_row[c] - 2 <= r <= lab.ilm_row[c] + 10


def test_galvo_linear_model_holds_for_true_parameters() -> None:
    cfg = load_twin_config()
    rig = Rig(cfg, "eye1")
    R, T = rig.galvo_RT()
    pose = rig.camera_pose()
    for V in ([0.0, 0.0], [1.5, -1.0], [-2.0, 2.5], [3.0, 1.0]):
        V = np.array(V)
        X = pose.project(pose.focal_plane_point(rig.galvo.beam(V)))
        assert np.linalg.norm(X - (R @ V + T)) < 3.0  # small nonlinearity (cubic + distortion)
    cfg2 = load_twin_config()
    cfg2.galvo.cubic = 0.0
    cfg2.camera.k1 = 0.0
    rig2 = Rig(cfg2, "eye1")
    R2, T2 = rig2.galvo_RT()
    p2 = rig2.camera_pose()
    for V in ([0.0, 0.0], [1.5, -1.0], [-4.0, 3.5]):
        V = np.array(V)
        X = p2.project(p2.focal_plane_point(rig2.galvo.beam(V)))
        assert np.linalg.norm(X - (R2 @ V + T2)) < 1e-6
    # R is not a scaled identity: the galvo is rotated against the image
    assert abs(R[0, 1]) > 0.2 * abs(R[0, 0])


def test_galvo_calibration_from_viewing_card_recovers_R_T() -> None:
    from shared.clock import SimClock
    from shared.twin.drivers import SimCamera, SimOCTScanner

    rig = Rig(eye="eye3")
    clk = SimClock()
    cam = SimCamera(clock=clk, rig=rig, seed=3)
    sc = SimOCTScanner(clock=clk, rig=rig, seed=3)
    sc.set_viewing_card(True)
    Vs, Xs = [], []
    for v1 in (-2.0, 0.0, 2.0):
        for v2 in (-2.0, 0.0, 2.0):
            V = np.array([v1, v2])
            sc.point_beam(V)
            img = cam.read().image.astype(np.float32)
            w = np.clip(img[..., 1] - img[..., 0] - 40.0, 0, None)
            yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
            Vs.append(V)
            Xs.append([float((w * xx).sum() / w.sum()), float((w * yy).sum() / w.sum())])
    Vs, Xs = np.array(Vs), np.array(Xs)
    Vm, Xm = Vs.mean(0), Xs.mean(0)
    A, B = (Vs - Vm).T, (Xs - Xm).T
    R_hat = np.linalg.solve(A @ A.T, A @ B.T).T
    T_hat = Xm - R_hat @ Vm
    R, T = rig.galvo_RT()
    assert np.allclose(R_hat, R, rtol=0.03, atol=1.0)
    assert np.linalg.norm(T_hat - T) < 2.0
    sc.set_viewing_card(False)


def test_cscan_slice_spacing(rig: Rig) -> None:
    from shared.clock import SimClock
    from shared.twin.drivers import SimOCTScanner, acquire_volume

    sc = SimOCTScanner(clock=SimClock(), rig=rig, seed=0)
    v0, dv = np.array([0.2, 0.1]), np.array([1.0, 0.9])
    vol = acquire_volume(sc, v0, dv, 5, 13.6e-6)
    assert len(vol) == 5 and all(b.image.shape == (1024, 512) for b in vol)
    ab = np.array([rig.galvo.beam(b.v0) for b in vol])
    d = rig.galvo.beam(v0 + 0.01 * dv) - rig.galvo.beam(v0 - 0.01 * dv)
    n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    steps = np.diff(ab @ n)
    assert np.allclose(np.abs(steps), 13.6e-6, rtol=0.02)
    assert np.allclose(np.diff(ab @ (d / np.linalg.norm(d))), 0.0, atol=0.5e-6)  # no shift along the scan
    assert np.allclose(vol[2].v0, v0)


def test_scan_coordinates_round_trip(rig: Rig) -> None:
    v0, dv = np.array([0.5, -0.3]), np.array([1.1, 0.7])
    geo = bscan_geometry(rig, v0, dv, 512, 0.0, rig.static_truth())
    for c in (3, 200, 509):
        P = geo.origins[c] + 300 * 2.6e-6 * geo.beam
        col, row, dist = scan_coordinates(rig, v0, dv, 512, P)
        assert abs(col - c) < 1e-3 and abs(row - 300) < 1e-3 and dist < 1e-9
