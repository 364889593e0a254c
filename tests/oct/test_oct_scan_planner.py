"""Scan geometry (paper eqs. 7-10) and the planner's smoothing, hold-last-good and clamping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.oct.calibration import GalvoCalibration
from services.oct.scan_planner import Detection, PlannerConfig, ScanPlanner, clip_scan, geometry_for
from shared.geometry import point_line_distance

R = np.array([[48.0, -9.0], [7.0, 51.0]])
T = np.array([318.0, 243.0])
CAL = GalvoCalibration(R=R, T=T, rig_id="rig0", created_unix=0.0)
V_MIN, V_MAX = np.array([-10.0, -10.0]), np.array([10.0, 10.0])


def _det(tip, base, t, conf=0.9, visible=True, seq=1):
    return Detection(np.asarray(tip, float), np.asarray(base, float), conf, visible, t, seq)


def _line_through(plan_x0, plan_dx, point):
    """Distance of ``point`` from the scan line and the scan parameter t of its foot."""
    d = point_line_distance(point, plan_x0, plan_dx)
    t = float(np.dot(point - plan_x0, plan_dx) / np.dot(plan_dx, plan_dx))
    return d, t


@pytest.mark.parametrize("offset", [0.0, 0.25, -0.3])
def test_scan_line_passes_through_tip_along_axis(offset):
    rng = np.random.default_rng(0)
    cfg = PlannerConfig(center_offset=offset, angle_tau_s=0.0)
    for k in range(200):
        tip = rng.uniform([100, 80], [540, 400])
        ang = rng.uniform(-math.pi, math.pi)
        base = tip - 50.0 * np.array([math.cos(ang), math.sin(ang)])
        planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
        plan = planner.update(_det(tip, base, t=float(k)))
        assert plan.tracking and not plan.stale and not plan.clamped
        # The galvo line V(t) = V0 + t dV, mapped through the calibration, is the image line.
        for t in (-1.0, -0.3, 0.0, 0.7, 1.0):
            assert np.allclose(CAL.pixel_for(plan.v0 + t * plan.dv), plan.x0_px + t * plan.dx_px, atol=1e-9)
        geo = geometry_for(
            CAL,
            plan.v0,
            plan.dv,
            n_alines=512,
            n_depth=1024,
            aline_spacing_m=5.3e-6,
            depth_spacing_m=2.6e-6,
            start_time=0,
            end_time=0,
            tracking=True,
            stale=False,
        )
        dist, t_tip = _line_through(geo.x0_px, geo.dx_px, tip)
        assert dist < 0.5  # the tip lies on the scan line (microscope frame)
        assert t_tip == pytest.approx(-2.0 * offset, abs=1e-6)
        axis = (tip - base) / np.linalg.norm(tip - base)
        assert np.dot(geo.dx_px / np.linalg.norm(geo.dx_px), axis) > 1 - 1e-9  # along the tool, base -> tip
        assert 2 * np.linalg.norm(geo.dx_px) == pytest.approx(cfg.scan_length_px)
        # Column mapping: the column of the tip maps back onto the tip.
        col = (t_tip + 1.0) * geo.n_alines / 2.0 - 0.5
        assert np.linalg.norm(geo.column_to_image_px(col) - tip) < 0.5


def test_default_scan_length_is_512_alines_at_5_3_um():
    cfg = PlannerConfig()
    assert cfg.scan_length_m == pytest.approx(512 * 5.3e-6)
    assert cfg.scan_length_px == pytest.approx(512 * 5.3 / 13.6)


def test_angle_smoothing_reduces_jitter_and_follows_real_turns():
    rng = np.random.default_rng(2)
    tip = np.array([320.0, 240.0])
    raw, smooth = [], []
    planner = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(angle_tau_s=0.1))
    for k in range(300):
        a = 0.4 + rng.normal(0, 0.05)
        plan = planner.update(_det(tip, tip - 50 * np.array([math.cos(a), math.sin(a)]), t=k / 30.0))
        raw.append(a)
        smooth.append(math.atan2(plan.dx_px[1], plan.dx_px[0]))
    assert np.std(smooth[30:]) < 0.5 * np.std(raw[30:])
    assert abs(np.mean(smooth[30:]) - 0.4) < 0.02
    # A real turn of the tool is followed within a few time constants.
    for k in range(300, 330):
        plan = planner.update(_det(tip, tip - 50 * np.array([math.cos(1.2), math.sin(1.2)]), t=k / 30.0))
    assert abs(math.atan2(plan.dx_px[1], plan.dx_px[0]) - 1.2) < 0.01


def test_hold_last_good_when_low_confidence_invisible_or_timed_out():
    cfg = PlannerConfig(detection_timeout_s=0.3, min_confidence=0.5)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    first = planner.plan(0.0)
    assert not first.tracking and not first.stale  # nothing seen yet: the default scan
    good = planner.update(_det([300, 200], [260, 230], t=1.0))
    assert good.tracking and planner.plan(1.1).tracking
    low = planner.update(_det([500, 100], [460, 130], t=1.15, conf=0.2))
    assert low.stale and not low.tracking and np.allclose(low.v0, good.v0)
    assert planner.plan(1.16).stale  # stays held until a good detection comes back
    again = planner.update(_det([310, 205], [270, 235], t=1.2))
    assert again.tracking and not again.stale and not np.allclose(again.v0, good.v0)
    assert planner.plan(1.4).tracking
    timed_out = planner.plan(1.6)  # 0.4 s after the last detection, on the receiver's clock
    assert timed_out.stale and np.allclose(timed_out.v0, again.v0) and "no detection" in timed_out.reason
    hidden = planner.update(_det([0, 0], [0, 0], t=1.7, visible=False))
    assert hidden.stale and np.allclose(hidden.v0, again.v0)


def test_clamps_to_voltage_limits_and_keeps_the_line():
    v_min, v_max = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    planner = ScanPlanner(CAL, v_min, v_max, PlannerConfig(center_offset=0.25, angle_tau_s=0.0))
    tip = CAL.pixel_for(np.array([1.9, 0.0]))  # near the edge of reach
    plan = planner.update(_det(tip, tip - [50.0, 0.0], t=0.0))
    assert plan.clamped
    for t in (-1.0, 1.0):
        v = plan.v0 + t * plan.dv
        assert np.all(v >= v_min - 1e-9) and np.all(v <= v_max + 1e-9)
    dist, t_tip = _line_through(plan.x0_px, plan.dx_px, tip)
    assert dist < 0.5 and -1.0 <= t_tip <= 1.0  # still on the line and within the scan
    # Completely out of reach: centre clamped into the box, both ends inside.
    v0, dv, clamped = clip_scan(np.array([5.0, 0.0]), np.array([0.0, 1.0]), v_min, v_max)
    assert clamped and np.allclose(v0, [2.0, 0.0]) and np.all(np.abs(v0 + dv) <= 2.0 + 1e-12)
    v0, dv, clamped = clip_scan(np.array([0.0, 0.0]), np.array([1.0, 1.0]), v_min, v_max)
    assert not clamped and np.allclose(dv, [1.0, 1.0])


def test_fixed_mode_never_follows():
    planner = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(mode="fixed"))
    first = planner.update(_det([300, 200], [260, 230], t=0.0))
    later = planner.update(_det([400, 300], [360, 290], t=0.1))
    assert np.allclose(first.v0, later.v0) and not later.tracking
    assert np.allclose(planner.plan(10.0).v0, first.v0) and not planner.plan(10.0).stale


def test_slice_offset_is_perpendicular():
    planner = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(angle_tau_s=0.0))
    plan = planner.update(_det([300, 200], [260, 230], t=0.0))
    sl = plan.slice_offset(3 * 13.6e-6, CAL, planner.limits)
    d = sl.x0_px - plan.x0_px
    assert np.linalg.norm(d) == pytest.approx(3.0)
    assert abs(np.dot(d, plan.dx_px)) < 1e-9 and np.allclose(sl.dx_px, plan.dx_px)


def test_prediction_compensates_latency_and_holds_without_extrapolating():
    cfg = PlannerConfig(angle_tau_s=0.0, predict=True, max_predict_s=0.15)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    rng = np.random.default_rng(4)
    vel = np.array([0.0, 20.0])  # px/s, across the axis
    axis = np.array([1.0, 0.0])
    for k in range(10):
        t_cap = k / 30.0
        tip = np.array([300.0, 200.0]) + vel * t_cap + rng.normal(0, 0.3, 2)
        planner.update(Detection(tip, tip - 50 * axis, 0.9, True, time=t_cap + 0.03, seq=k, capture_time=t_cap))
    t_last = 9 / 30.0
    t_target = t_last + 0.08  # detection latency plus half a B-scan
    plan = planner.plan(now=t_last + 0.075, t_target=t_target)
    truth = np.array([300.0, 200.0]) + vel * t_target
    assert plan.tracking and point_line_distance(truth, plan.x0_px, plan.dx_px) < 0.5
    unpredicted = planner._good
    assert point_line_distance(truth, unpredicted.x0_px, unpredicted.dx_px) > 1.0  # 1.6 px behind without it
    # Horizon is bounded: far-future targets extrapolate at most max_predict_s.
    far = planner.plan(now=t_last + 0.1, t_target=t_last + 5.0)
    capped = np.array([300.0, 200.0]) + vel * (t_last + 0.15)
    assert point_line_distance(capped, far.x0_px, far.dx_px) < 0.5
    # Once the detections stop, the held scan sits where the tool was last seen.
    held = planner.plan(now=t_last + 1.0, t_target=t_last + 1.0)
    assert held.stale and point_line_distance(planner._last_good.tip_px, held.x0_px, held.dx_px) < 1e-6
    no_pred = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(predict=False, angle_tau_s=0.0))
    no_pred.update(Detection(np.array([300.0, 200.0]), np.array([250.0, 200.0]), 0.9, True, time=0.0, capture_time=0.0))
    no_pred.update(Detection(np.array([300.0, 210.0]), np.array([250.0, 210.0]), 0.9, True, time=0.1, capture_time=0.1))
    assert np.allclose(no_pred.plan(0.12, 0.2).v0, no_pred._good.v0)


def _perp_offset_m(planner, plan, tip):
    """Signed sideways distance (m) of the scan line from ``tip``, along the planner's normal."""
    u = plan.dx_px / np.linalg.norm(plan.dx_px)
    n = np.array([-u[1], u[0]])
    return float((plan.x0_px - tip) @ n) * planner.config.microscope_px_m


def test_plane_search_steps_sideways_on_misses_and_keeps_the_offset_that_hits():
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1, plane_search_max_steps=2)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    t = 0.0
    planner.update(_det(tip, base, t))
    assert _perp_offset_m(planner, planner.plan(t), tip) == pytest.approx(0.0, abs=1e-12)
    seen = []
    for _k in range(5):  # every B-scan misses: 0 -> +s -> -s -> +2s -> -2s -> 0
        t += 0.01
        planner.update(_det(tip, base, t))
        planner.observe(scan_start=t, tip_found=False, confidence=0.0, tracking=True, now=t)
        seen.append(round(_perp_offset_m(planner, planner.plan(t), tip) / cfg.plane_step_m, 6))
    assert seen == [1.0, -1.0, 2.0, -2.0, 0.0]
    # A verdict on a B-scan acquired before the last step is not evidence about the new offset.
    planner.observe(scan_start=t - 0.005, tip_found=False, confidence=0.0, tracking=True, now=t)
    assert planner.plane_offset_m == 0.0
    t += 0.01
    planner.observe(scan_start=t, tip_found=False, confidence=0.0, tracking=True, now=t)  # -> +s
    t += 0.01
    planner.observe(scan_start=t, tip_found=True, confidence=0.9, tracking=True, now=t)  # hit: keep +s
    assert planner.plane_offset_m == pytest.approx(cfg.plane_step_m)
    seen = []
    for _ in range(5):  # lost again: the neighbours of +s first (the one nearer the detected tip first)
        t += 0.01
        planner.observe(scan_start=t, tip_found=False, confidence=0.0, tracking=True, now=t)
        seen.append(round(planner.plane_offset_m / cfg.plane_step_m, 6))
    assert seen == [0.0, 2.0, -1.0, -2.0, 1.0]  # the grid bounds it: never beyond +-2s
    t += 0.01
    planner.observe(scan_start=t, tip_found=True, confidence=0.1, tracking=True, now=t)  # unconfident: a miss
    assert planner.plane_offset_m == pytest.approx(0.0)


def test_plane_search_follows_a_tip_drifting_off_the_plane():
    """As the needle is lowered the parallax shrinks: the needle drifts from +2s towards 0 beside the line
    through its detected tip.  Searching around the last hit finds it at the neighbouring offset after
    ``plane_misses_to_step`` misses each time (a search around the detected tip would sweep through the
    far side first)."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=2)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    t, misses = 0.0, 0
    for k in range(300):
        t += 0.01
        true_off = 2 * cfg.plane_step_m * (1.0 - k / 300)  # 24 um -> 0 um
        planner.update(_det(tip, base, t))
        found = abs(_perp_offset_m(planner, planner.plan(t), tip) - true_off) <= 6e-6
        misses += not found
        planner.observe(scan_start=t, tip_found=found, confidence=0.9 if found else 0.0, tracking=True, now=t + 0.001)
    assert misses <= 2 * 3 + 2 * 2 + 2  # a sweep of 0, +s, -s to find it at +2s, then two misses at each of +s and 0
    assert planner.plane_offset_m == pytest.approx(0.0)


def _locked_at_minus_one_step():
    """A planner whose search found the needle at -s (a needle along x, one miss per step)."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    planner.update(_det(tip, base, 0.0))
    planner.observe(scan_start=0.01, tip_found=False, confidence=0.0, tracking=True, now=0.01)  # -> +s
    planner.observe(scan_start=0.02, tip_found=False, confidence=0.0, tracking=True, now=0.02)  # -> -s
    planner.observe(scan_start=0.03, tip_found=True, confidence=0.9, tracking=True, now=0.03)  # lock -s
    return cfg, planner, tip, base


def test_plane_search_lock_is_dropped_when_the_tip_moves_away():
    cfg, planner, tip, base = _locked_at_minus_one_step()
    across = np.array([0.0, cfg.plane_lock_move_px + 1.0])  # the axis runs along x
    planner.update(_det(tip + across, base + across, 0.04))
    planner.observe(scan_start=0.05, tip_found=False, confidence=0.0, tracking=True, now=0.05)
    # Around the detected tip again: from -s the order of the 0-centred sweep goes on (+2s), not back to 0.
    assert planner.plane_offset_m == pytest.approx(2 * cfg.plane_step_m)


@pytest.mark.parametrize("along_px, kept", [(25.0, True), (45.0, False)])
def test_a_needle_sliding_along_its_axis_keeps_the_lock(along_px, kept):
    """An insertion moves the detected tip along the needle's own axis: the offset that showed the needle
    still does, so a miss then searches around it; far along the axis the lock goes as a sideways move's does."""
    cfg, planner, tip, base = _locked_at_minus_one_step()
    along = np.array([along_px, 0.0])
    planner.update(_det(tip + along, base + along, 0.04))
    assert planner.plane_offset_m == pytest.approx(-cfg.plane_step_m)  # the locked offset is in use
    planner.observe(scan_start=0.05, tip_found=False, confidence=0.0, tracking=True, now=0.05)
    # Kept: the neighbours of -s, the one nearer 0 first (0); dropped: the 0-centred sweep goes on from -s (+2s).
    assert planner.plane_offset_m == pytest.approx(0.0 if kept else 2 * cfg.plane_step_m)


def test_a_fruitless_sweep_widens_the_search_until_it_finds_a_needle_far_off_and_a_new_track_narrows_it():
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1, detection_timeout_s=0.3)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    true_off = -7 * cfg.plane_step_m  # the microscope's tip is biased 84 µm beside the needle
    t, visited = 0.0, []
    for _ in range(60):
        t += 0.01
        planner.update(_det(tip, base, t))
        found = abs(planner.plane_offset_m - true_off) < 0.5 * cfg.plane_step_m
        planner.observe(scan_start=t, tip_found=found, confidence=0.9 if found else 0.0, tracking=True, now=t)
        visited.append(planner.plane_offset_m)
        if found:
            break
    assert planner.plane_offset_m == pytest.approx(true_off) and planner.n_widened >= 2
    assert max(abs(o) for o in visited) <= cfg.plane_search_max_steps * cfg.plane_step_m + 1e-12
    for _ in range(5):  # it stays on the needle
        t += 0.01
        planner.update(_det(tip, base, t))
        planner.observe(scan_start=t, tip_found=True, confidence=0.9, tracking=True, now=t)
    assert planner.plane_offset_m == pytest.approx(true_off)
    planner.update(_det(tip, base, t + 1.0))  # a new track: back to the first ring, at 0
    assert planner.plane_offset_m == 0.0
    for _ in range(4):  # within one sweep of the first ring
        t += 0.01
        planner.observe(scan_start=t + 1.0, tip_found=False, confidence=0.0, tracking=True, now=t + 1.0)
        assert abs(planner.plane_offset_m) <= cfg.plane_search_steps * cfg.plane_step_m + 1e-12


def test_a_widened_sweep_visits_the_inner_offsets_again_before_widening_further():
    """A needle that settles onto an inner offset after the first sweep missed it (it was still moving)
    is found on the wider sweep, not left behind while the search runs outwards."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1, detection_timeout_s=0.3)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    t, visited = 0.0, [planner.plane_offset_m]
    while planner.n_widened < 2:
        t += 0.01
        planner.update(_det(tip, base, t))
        planner.observe(scan_start=t, tip_found=False, confidence=0.0, tracking=True, now=t)
        visited.append(planner.plane_offset_m)
    s = cfg.plane_step_m
    first, wide = visited[:5], visited[5:-1]  # the first ring's sweep, then the second ring's
    assert sorted(first) == pytest.approx(sorted([0.0, s, -s, 2 * s, -2 * s]))
    assert sorted(wide) == pytest.approx(sorted(k * s for k in range(-4, 5)))  # every offset once
    assert wide[:4] == pytest.approx([3 * s, -3 * s, 4 * s, -4 * s])  # the new ones first


def test_misses_while_the_needle_moves_restart_the_sweep_beside_it():
    """The plane lags a moving needle: its misses then say nothing about the offset, so the search
    stays on the first ring instead of widening."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1, detection_timeout_s=0.3)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    t = 0.0
    for i in range(40):
        t += 0.01
        shift = np.array([0.0, 4.0 * i])  # 4 px per B-scan across the needle's axis
        planner.update(_det(tip + shift, base + shift, t))
        planner.observe(scan_start=t, tip_found=False, confidence=0.0, tracking=True, now=t)
        assert abs(planner.plane_offset_m) <= cfg.plane_search_steps * cfg.plane_step_m + 1e-12
    assert planner.n_widened == 0


def test_plane_search_cannot_walk_away_and_restarts_with_a_new_track():
    """False hits and a moving needle must not ratchet the plane outwards; a new track starts at 0."""
    cfg = PlannerConfig(
        angle_tau_s=0.0, predict=False, plane_misses_to_step=1, detection_timeout_s=0.3, plane_search_max_steps=2
    )
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    rng = np.random.default_rng(3)
    t = 0.0
    for _ in range(500):
        t += 0.01
        planner.update(_det(tip, base, t))
        found = bool(rng.random() < 0.4)
        planner.observe(scan_start=t, tip_found=found, confidence=0.9, tracking=True, now=t)
        assert abs(planner.plane_offset_m) <= cfg.plane_search_steps * cfg.plane_step_m + 1e-12
    while planner.plane_offset_m == 0.0:
        t += 0.01
        planner.observe(scan_start=t, tip_found=False, confidence=0.0, tracking=True, now=t)
    planner.update(_det(tip, base, t + 1.0))  # after a gap longer than the detection timeout
    assert planner.plane_offset_m == 0.0


def test_plane_search_needs_a_fresh_detection_and_a_tracking_bscan():
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, detection_timeout_s=0.3)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    planner.observe(scan_start=0.0, tip_found=False, confidence=0.0, tracking=True, now=0.0)  # nothing yet
    assert planner.plane_offset_m == 0.0
    tip, base = np.array([300.0, 200.0]), np.array([260.0, 230.0])
    planner.update(_det(tip, base, 0.0))
    planner.observe(scan_start=0.01, tip_found=False, confidence=0.0, tracking=False, now=0.01)  # held scan
    assert planner.plane_offset_m == 0.0
    planner.plan(1.0)  # the detection timed out: the scan is held
    planner.observe(scan_start=1.0, tip_found=False, confidence=0.0, tracking=True, now=1.0)
    assert planner.plane_offset_m == 0.0
    off = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(plane_search=False, predict=False))
    off.update(_det(tip, base, 0.0))
    off.observe(scan_start=0.01, tip_found=False, confidence=0.0, tracking=True, now=0.01)
    assert off.plane_offset_m == 0.0


@pytest.mark.parametrize("bias_um", [-30.0, -20.0, 0.0, 17.0, 30.0])
def test_plane_search_finds_a_biased_needle_within_a_few_bscans(bias_um):
    """The needle sits ``bias_um`` beside the line through its detected tip (calibration residual,
    parallax); a B-scan shows the tip within +-15 um of it.  The search must find it within one
    sweep and then stay on it."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([350.0, 260.0]), np.array([310.0, 290.0])
    hits, t = [], 0.0
    for _k in range(20):
        t += 1 / 30
        planner.update(_det(tip, base, t))
        plan = planner.plan(t)
        found = abs(_perp_offset_m(planner, plan, tip) - bias_um * 1e-6) <= 15e-6
        hits.append(found)
        planner.observe(scan_start=t, tip_found=found, confidence=0.9 if found else 0.0, tracking=True, now=t + 0.001)
    first = hits.index(True)
    assert first <= cfg.plane_misses_to_step * 2 * cfg.plane_search_steps
    assert all(hits[first:])


def test_one_miss_at_a_good_offset_does_not_move_the_plane():
    """Nets miss a well-placed needle now and then; only ``plane_misses_to_step`` misses in a row step."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=2)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    planner.update(_det([320.0, 240.0], [270.0, 240.0], 0.0))
    for k, found in enumerate([False, True, False, True, False]):
        planner.observe(scan_start=0.01 * k, tip_found=found, confidence=0.9, tracking=True, now=0.01 * k)
        assert planner.plane_offset_m == 0.0
    planner.observe(scan_start=0.06, tip_found=False, confidence=0.0, tracking=True, now=0.06)
    assert planner.plane_offset_m == pytest.approx(cfg.plane_step_m)


def test_parallax_correction_centres_the_scan_below_a_raised_tip():
    """The scan goes through pp + (tip - pp)(1 - h/D) once a B-scan gave the tip's height h; not before,
    not with the correction off, and a new track forgets the height."""
    pp = np.array([320.0, 240.0])
    cfg = PlannerConfig(
        angle_tau_s=0.0, predict=False, plane_search=False, camera_distance_m=0.15, camera_principal_px=tuple(pp)
    )
    tip, base = np.array([420.0, 190.0]), np.array([380.0, 170.0])
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    assert np.allclose(planner.update(_det(tip, base, 0.0)).x0_px, tip)  # no height yet: no correction
    planner.observe(0.0, True, 0.9, True, 0.01, tip_height_m=1.5e-3)
    want = pp + (tip - pp) * (1.0 - 1.5e-3 / 0.15)
    plan = planner.update(_det(tip, base, 0.02))
    assert np.allclose(plan.x0_px, want) and np.linalg.norm(plan.x0_px - tip) > 1.0
    assert np.allclose(CAL.pixel_for(plan.v0), want)
    planner.observe(0.02, True, 0.1, True, 0.03, tip_height_m=0.0)  # not confident: the height stays
    assert np.allclose(planner.update(_det(tip, base, 0.04)).x0_px, want)
    assert np.allclose(planner.update(_det(tip, base, 5.0)).x0_px, tip)  # a new track (timed out)
    off = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(angle_tau_s=0.0, predict=False, plane_search=False))
    off.observe(0.0, True, 0.9, True, 0.01, tip_height_m=1.5e-3)
    assert np.allclose(off.update(_det(tip, base, 0.02)).x0_px, tip)


def test_parallax_correction_puts_the_beam_below_the_tip_on_the_twin():
    """On the twin's camera (pinhole 150 mm above focus, principal point a few px off centre, distortion)
    a tip 1.5 mm above focus appears 10-22 µm off the beam position below it; corrected, < 1.5 µm."""
    from shared.twin.rig import Rig

    pose = Rig(None, "eye1").camera_pose()
    planner = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(camera_distance_m=0.15))  # principal point: centre
    planner.observe(0.0, True, 0.9, True, 0.0, tip_height_m=1.5e-3)
    for ab in ([1.3e-3, 0.0], [0.5e-3, -0.9e-3], [-1.8e-3, 1.2e-3]):
        below = pose.focal_plane_point(np.array(ab))
        seen = pose.project(below - 1.5e-3 * pose.Rwc[:, 2])
        beam = pose.project(below)
        px_um = 13.6
        assert 10.0 < np.linalg.norm(seen - beam) * px_um < 22.0
        assert np.linalg.norm(planner.beam_point(seen) - beam) * px_um < 1.5


def test_plane_search_does_not_lock_onto_a_grazing_plane():
    """A confident tip far behind where the scan put it (a plane beside the needle shows the shaft ending
    short of the tip) is a miss: the search moves on, and locks where the tip shows where it was put."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    planner.update(_det([320.0, 240.0], [270.0, 240.0], 0.0))
    behind = -(cfg.plane_max_behind_m + 15e-6)
    planner.observe(scan_start=0.01, tip_found=True, confidence=0.9, tracking=True, now=0.01, tip_along_m=behind)
    assert planner.plane_offset_m == pytest.approx(cfg.plane_step_m)  # grazing: stepped on
    planner.observe(scan_start=0.02, tip_found=True, confidence=0.9, tracking=True, now=0.02, tip_along_m=8e-6)
    assert planner.plane_offset_m == pytest.approx(cfg.plane_step_m)  # at the placed tip (+8 µm ahead): kept
    planner.observe(
        scan_start=0.03,
        tip_found=True,
        confidence=0.9,
        tracking=True,
        now=0.03,
        tip_along_m=-(cfg.plane_max_behind_m - 5e-6),
    )  # a little behind: still a hit
    assert planner.plane_offset_m == pytest.approx(cfg.plane_step_m)
    shifted = ScanPlanner(
        CAL, V_MIN, V_MAX, PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1, center_offset=0.25)
    )
    shifted.update(_det([320.0, 240.0], [270.0, 240.0], 0.0))
    placed = -0.25 * shifted.config.scan_length_m  # the tip sits a quarter of the line behind the centre
    shifted.observe(scan_start=0.01, tip_found=True, confidence=0.9, tracking=True, now=0.01, tip_along_m=placed)
    assert shifted.plane_offset_m == 0.0


def test_a_held_line_takes_only_the_slide_along_the_axis_from_detections():
    """Inserting, the needle moves along its own axis: the scan line stays where the needle was, however the
    microscope's tip estimate wanders across the axis, and follows the detections again once released."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_search=False)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])  # the axis runs along x
    for i in range(5):
        planner.update(_det(tip, base, 0.01 * i))
    planner.hold_line(True)
    assert planner.holding_line
    wander = np.array([15.0, 1.5])  # 15 px along the axis, 1.5 px (~20 µm) across it
    plan = planner.update(_det(tip + wander, base + wander, 0.06))
    assert plan.tracking and not plan.stale
    assert plan.tip_px == pytest.approx(tip + [15.0, 0.0])  # slid along the held line, not across
    assert _perp_offset_m(planner, plan, tip) == pytest.approx(0.0, abs=1e-9)
    planner.hold_line(False)
    plan = planner.update(_det(tip + wander, base + wander, 0.07))
    assert plan.tip_px == pytest.approx(tip + wander)


def test_holding_the_line_before_any_detection_holds_nothing():
    planner = ScanPlanner(CAL, V_MIN, V_MAX, PlannerConfig(angle_tau_s=0.0, predict=False))
    planner.hold_line(True)
    assert not planner.holding_line


def _missed(planner, tip, base, t, n):
    for _ in range(n):
        t += 0.01
        planner.update(_det(tip, base, t))
        planner.observe(scan_start=t, tip_found=False, confidence=0.0, tracking=True, now=t)
    return t


def test_b_scans_that_keep_missing_ask_for_cross_scans_through_behind_and_ahead_of_the_tip():
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, cross_scan_after_misses=4)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])  # the axis runs along +x
    planner.update(_det(tip, base, 0.0))
    t = _missed(planner, tip, base, 0.0, 3)
    assert planner.cross_plan() is None
    t = _missed(planner, tip, base, t, 1)
    behind_px = cfg.cross_scan_behind_m / cfg.microscope_px_m
    centres = []
    for _ in range(3):
        plan = planner.cross_plan()
        assert plan is not None and plan.reason == "cross-scan"
        assert abs(plan.dx_px[0]) < 1e-9  # across the axis
        assert 2 * np.linalg.norm(plan.dx_px) * cfg.microscope_px_m == pytest.approx(cfg.cross_scan_length_m)
        centres.append(round(float(plan.x0_px[0] - tip[0]) / behind_px, 9))
        planner.observe_cross(None, t)  # nothing there
    assert centres == [0.0, -1.0, 1.0]  # through the tip, behind it (towards the base), ahead
    assert planner.cross_plan() is None  # until the next misses
    assert planner.cross.n_scans == 3 and planner.cross.n_found == 0


def _asking_for_a_cross_scan(after_misses):
    """A planner (a needle along x) whose B-scans missed ``after_misses`` times, and the cross-scan it asks for."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, cross_scan_after_misses=after_misses)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    planner.update(_det(tip, base, 0.0))
    t = _missed(planner, tip, base, 0.0, after_misses)
    plan = planner.cross_plan()
    assert plan is not None
    return cfg, planner, tip, base, t, plan


def test_a_cross_scan_that_finds_the_needle_moves_the_plane_there_beyond_the_search_grid():
    """The microscope's tip is 150 µm beside the needle (a defocused start), further than the plane search
    reaches: the cross-scan measures it, the tracking line moves there and searches around it; once the
    detected tip moves on, the offset goes (it was that place's)."""
    cfg, planner, tip, base, t, plan = _asking_for_a_cross_scan(2)
    true_off = -150e-6
    needle_px = plan.x0_px + np.array([0.0, true_off / cfg.microscope_px_m])  # the planner's normal is +y here
    planner.observe_cross(CAL.voltage_for(needle_px), t)
    assert planner.cross.n_found == 1 and planner.plane_offset_m == pytest.approx(true_off)
    assert abs(true_off) > cfg.plane_max_offset_m
    track = planner.plan(t + 0.01)
    assert _perp_offset_m(planner, track, tip) == pytest.approx(true_off)
    assert track.reason == "tracking (cross-scan)"
    t = _missed(planner, tip, base, t + 0.01, cfg.plane_misses_to_step)  # a miss there: its neighbours
    assert abs(planner.plane_offset_m - true_off) == pytest.approx(cfg.plane_step_m)
    moved = np.array([0.0, cfg.plane_lock_move_px + 1.0])
    planner.observe(scan_start=t, tip_found=True, confidence=0.9, tracking=True, now=t)  # lock it
    planner.update(_det(tip + moved, base + moved, t + 0.01))
    assert planner.plane_offset_m == 0.0


def test_a_cross_scan_outside_its_reach_or_a_held_line_changes_nothing():
    cfg, planner, tip, base, t, plan = _asking_for_a_cross_scan(1)
    far = plan.x0_px + np.array([0.0, 1.2 * cfg.cross_scan_max_offset_m / cfg.microscope_px_m])
    before = planner.plane_offset_m
    planner.observe_cross(CAL.voltage_for(far), t)
    assert planner.plane_offset_m == before and planner.cross.n_found == 0
    planner.hold_line(True)  # inserting: the line stays, no cross-scans
    _missed(planner, tip, base, t, 3)
    assert planner.cross_plan() is None


def test_a_base_reported_behind_the_tip_and_then_ahead_of_it_keeps_the_axis():
    cfg = PlannerConfig(angle_tau_s=0.08, predict=False)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    planner.update(_det(tip, base, 0.0))
    plan = planner.update(_det(tip, 2 * tip - base, 0.03))  # the net's base flipped to the other side
    u = plan.dx_px / np.linalg.norm(plan.dx_px)
    assert u @ (tip - base) / np.linalg.norm(tip - base) == pytest.approx(1.0)


def _still_and_locked(cfg, offset_steps=1):
    """A planner locked at ``offset_steps`` grid steps beside a still tip (detections every 30 ms for 0.4 s)."""
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    t = 0.0
    planner.update(_det(tip, base, t))
    order = [1, -1, 2, -2]  # the first ring's order from 0
    for _ in range(order.index(offset_steps) + 1):
        t = _missed(planner, tip, base, t, cfg.plane_misses_to_step)
    planner.observe(scan_start=t, tip_found=True, confidence=0.9, tracking=True, now=t, tip_height_m=1e-3)
    assert planner.plane_offset_m == pytest.approx(offset_steps * cfg.plane_step_m)
    for _ in range(14):
        t += 0.03
        planner.update(_det(tip, base, t))
    return planner, tip, base, t


def test_a_locked_plane_beside_a_still_needle_is_moved_onto_it_by_one_cross_scan():
    """The grid's +12 µm showed the tip, but the needle lies 3 µm beside the detected tip: once the tip stands
    still one cross-scan behind it measures that and the plane moves there; the next time only after the tip
    moved or was lowered."""
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1)
    planner, tip, base, t = _still_and_locked(cfg)
    plan = planner.cross_plan()
    assert plan is not None
    behind_px = cfg.cross_scan_behind_m / cfg.microscope_px_m
    assert plan.x0_px[0] == pytest.approx(tip[0] - behind_px)
    needle = plan.x0_px + np.array([0.0, 3e-6 / cfg.microscope_px_m])
    planner.observe_cross(CAL.voltage_for(needle), t)
    assert planner.plane_offset_m == pytest.approx(3e-6) and planner.cross.n_refined == 1
    assert planner.cross_plan() is None  # refined: not again while it stands there
    planner.observe(
        scan_start=t + 0.01, tip_found=True, confidence=0.9, tracking=True, now=t + 0.01, tip_height_m=0.8e-3
    )
    assert planner.cross_plan() is not None  # lowered by 0.2 mm: the parallax moved the needed offset


def test_a_refining_cross_scan_far_from_the_lock_is_not_the_needle():
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1)
    planner, tip, base, t = _still_and_locked(cfg)
    plan = planner.cross_plan()
    assert plan is not None
    shadow = plan.x0_px + np.array([0.0, (cfg.plane_step_m + 2 * cfg.cross_refine_max_m) / cfg.microscope_px_m])
    planner.observe_cross(CAL.voltage_for(shadow), t)
    assert planner.plane_offset_m == pytest.approx(cfg.plane_step_m) and planner.cross.n_refined == 0


def test_no_refinement_while_the_tip_moves():
    cfg = PlannerConfig(angle_tau_s=0.0, predict=False, plane_misses_to_step=1)
    planner = ScanPlanner(CAL, V_MIN, V_MAX, cfg)
    tip, base = np.array([320.0, 240.0]), np.array([270.0, 240.0])
    planner.update(_det(tip, base, 0.0))
    planner.observe(scan_start=0.0, tip_found=True, confidence=0.9, tracking=True, now=0.0)
    for k in range(15):  # sliding 1 px per detection along the axis: locked, never still
        d = np.array([float(k + 1), 0.0])
        planner.update(_det(tip + d, base + d, 0.03 * (k + 1)))
        assert planner.cross_plan() is None
