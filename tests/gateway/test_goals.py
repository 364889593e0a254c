"""Goal checks (pure): inside the image, between ILM and RPE, on the needle axis ahead of the tip."""
from __future__ import annotations

import numpy as np
from gw_support import perception

from services.gateway.goals import axis_offset_m, check_bscan_goal, check_microscope_goal, layer_rows


def test_microscope_goal_inside_image():
    assert check_microscope_goal([0.0, 0.0], 640, 480).ok
    assert check_microscope_goal([639.9, 479.9], 640, 480).ok
    for px in ([640.0, 0.0], [0.0, 480.0], [-0.1, 5.0], [float("nan"), 1.0], [1.0]):
        v = check_microscope_goal(px, 640, 480)
        assert not v.ok and v.code == "outside_image" and v.message
    assert check_microscope_goal([1.0, 1.0], 0, 0).code == "outside_image"


def test_layers_per_column():
    p = perception()
    p.ilm_row = np.linspace(100, 200, 512).astype(np.float32)
    p.layer_valid[10] = False
    assert layer_rows(p, 511.7)[0] == 200.0
    assert layer_rows(p, 10.2) is None
    assert layer_rows(p, -5.0)[0] == 100.0


def test_axis_offset_in_metres_with_anisotropic_pixels():
    p = perception(tip=(100.0, 100.0), base=(0.0, 100.0))  # horizontal needle
    p.geometry.aline_spacing_m, p.geometry.depth_spacing_m = 5.3e-6, 2.6e-6
    perp, along = axis_offset_m(p, [150.0, 110.0])
    assert np.isclose(perp, 10 * 2.6e-6) and np.isclose(along, 50 * 5.3e-6)


def test_bscan_goal_rules():
    p = perception()  # ILM 300, RPE 500, axis through (100,150) and (200,250), 2.6 µm pixels
    assert check_bscan_goal([260.0, 310.0], p, 512, 1024, 40e-6).ok
    assert check_bscan_goal([240.0, 290.0], p, 512, 1024, 40e-6).code == "above_ilm"
    assert check_bscan_goal([240.0, 300.0], p, 512, 1024, 40e-6).code == "above_ilm"  # on the ILM is not under it
    assert check_bscan_goal([350.0, 500.0], p, 512, 1024, 40e-6).code == "below_rpe"
    # On the axis 5 px (13 µm) above the RPE: fine without a floor, refused with the robot's 18 µm floor.
    assert check_bscan_goal([445.0, 495.0], p, 512, 1024, 40e-6).ok
    v = check_bscan_goal([445.0, 495.0], p, 512, 1024, 40e-6, min_above_rpe_m=18e-6)
    assert v.code == "near_rpe" and "13 µm above the RPE" in v.message
    assert check_bscan_goal([440.0, 490.0], p, 512, 1024, 40e-6, min_above_rpe_m=18e-6).ok  # 26 µm
    assert check_bscan_goal([400.0, 350.0], p, 512, 1024, 40e-6).code == "off_axis"
    # 10 px (26 µm) off the axis passes with a 40 µm tolerance and fails with 20 µm.
    off = [260.0 + 5 * 2 ** 0.5, 310.0 - 5 * 2 ** 0.5]
    assert check_bscan_goal(off, p, 512, 1024, 40e-6).ok
    assert check_bscan_goal(off, p, 512, 1024, 20e-6).code == "off_axis"
    # On the axis line but behind the tip.
    p2 = perception(tip=(200.0, 400.0), base=(100.0, 300.0))
    v = check_bscan_goal([150.0, 350.0], p2, 512, 1024, 40e-6)
    assert v.code == "off_axis" and "behind" in v.message
    assert check_bscan_goal([10.0, 10.0], None, 512, 1024, 40e-6).code == "no_perception"
    assert check_bscan_goal([512.0, 10.0], p, 512, 1024, 40e-6).code == "outside_image"
