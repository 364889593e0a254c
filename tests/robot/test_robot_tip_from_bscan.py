"""A tip the microscope network does not see, placed in the image from a B-scan that shows it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from services.robot.logic.tip_from_bscan import TipFromBScan
from services.robot.logic.types import BScanGeometry, BScanPerception, MicroscopeDetection

SEEN = MicroscopeDetection(received_t=1.0, tip_px=(300.0, 200.0), base_px=(340.0, 230.0), confidence=0.9)
LOST = replace(SEEN, tip_px=None, base_px=None, confidence=0.0)


def _bscan(received_t=1.05, tip_col=256.0, confidence=0.9, mapped=True) -> BScanPerception:
    n = 512
    geometry = (
        BScanGeometry(5.3e-6, 2.6e-6, n, 1024, x0_px=(310.0, 205.0), dx_px=(-100.0, 0.0))
        if mapped
        else (BScanGeometry(5.3e-6, 2.6e-6, n, 1024))
    )
    return BScanPerception(
        received_t=received_t,
        tip_px=(tip_col, 400.0),
        base_px=(tip_col + 60, 380.0),
        confidence=confidence,
        ilm_row=np.full(n, 500.0),
        rpe_row=np.full(n, 600.0),
        layer_valid=np.ones(n, bool),
        geometry=geometry,
        latency_s=0.04,
    )


def test_a_tip_the_network_sees_is_passed_on_unchanged():
    f = TipFromBScan(0.3, 0.5)
    assert f.fill(1.0, SEEN, None) is SEEN
    assert f.fill(1.05, None, _bscan()) is None and f.placed == 0


def test_a_lost_tip_is_placed_where_the_bscan_shows_it_captured_when_the_bscan_was():
    f = TipFromBScan(0.3, 0.5)
    f.fill(1.0, LOST, None)
    b = _bscan(tip_col=383.5)  # t = -1 + 768 / 512 = 0.5: 50 px along -u from x0
    det = f.fill(1.05, None, b)
    assert det is not None and det.from_bscan and det.estimated and f.placed == 1
    np.testing.assert_allclose(det.tip_px, (260.0, 205.0))
    assert det.capture_t == b.capture_t and det.confidence == 0.9
    # a tip inference placed from the base is still the network's: the B-scan's stands in only after that
    f.fill(1.1, replace(SEEN, estimated=True), None)
    assert f.fill(1.12, None, _bscan(received_t=1.12)) is None


def test_nothing_is_placed_without_a_recent_detection_a_confident_bscan_tip_or_its_place_in_the_image():
    f = TipFromBScan(0.3, 0.5)
    assert f.fill(1.0, None, _bscan()) is None  # no camera heard from yet
    f.fill(1.0, LOST, None)
    assert f.fill(1.6, None, _bscan(received_t=1.6)) is None  # the camera went quiet: not a glare
    assert f.fill(1.05, None, _bscan(confidence=0.2)) is None
    assert f.fill(1.05, None, _bscan(mapped=False)) is None
    assert f.fill(1.05, None, _bscan(tip_col=-10000.0)) is None  # the scan line's place puts it off the image
    assert f.placed == 0


def test_a_glare_over_the_goal_ends_navigation_aligned_on_tips_the_bscans_place():
    """The microscope network loses the tip within 60 µm of the goal (a glare there); B-scans carry their
    scan line's place in the image, through the true tip: navigation still ends at the hover height."""
    from test_robot_workflow import GOAL_PX, KIN, World

    from services.robot.logic.workflow import TaskState

    w = World(seed=5)
    sense = w.sense

    def glare_over_the_goal():
        det, b = sense()
        tip_img = w.cam.project(w.plant.tip)
        if det is not None and np.linalg.norm(tip_img - np.asarray(GOAL_PX)) < 60e-6 * w.cam.scale_px_per_m:
            det = replace(det, tip_px=None, base_px=None, confidence=0.0)
        if b is not None and b.tip_px is not None:
            d = KIN.needle_direction(w.plant.q)
            dx = -100.0 * d[:2] / np.linalg.norm(d[:2])  # the scan runs along the needle, 200 px long
            t_tip = -1.0 + (2.0 * b.tip_px[0] + 1.0) / b.geometry.n_alines
            x0 = tip_img - t_tip * dx
            b = replace(b, geometry=replace(b.geometry, x0_px=tuple(x0), dx_px=tuple(dx)))
        return det, b

    w.sense = glare_over_the_goal
    out = w.navigate_to_hover()
    assert out.workflow.state is TaskState.WAIT_BSCAN_GOAL and not w.stops
    assert w.loop.tip_from_bscan.placed > 0
    assert out.workflow.recoveries["tip_from_bscan"] == w.loop.tip_from_bscan.placed
    err_px = np.linalg.norm(w.cam.project(w.plant.tip) - np.asarray(GOAL_PX))
    assert err_px < 2.0, err_px


finite = st.floats(-1e12, 1e12, allow_nan=False)


@given(x0=st.tuples(finite, finite), dx=st.tuples(finite, finite), col=st.floats(0.0, 511.0))
def test_a_placed_tip_always_lies_inside_the_image(x0, dx, col):
    f = TipFromBScan(0.3, 0.5)
    f.fill(1.0, LOST, None)
    b = _bscan(tip_col=col)
    b = replace(b, geometry=replace(b.geometry, x0_px=x0, dx_px=dx))
    det = f.fill(1.05, None, b)
    assert det is None or (0.0 <= det.tip_px[0] <= 639.0 and 0.0 <= det.tip_px[1] <= 479.0)
