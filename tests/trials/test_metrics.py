"""Each metric against a hand-worked example."""

from __future__ import annotations

import math

import numpy as np
import pytest

from eyesurg.trials import metrics as mt


def test_nav_error_2d():
    # 3-4-5 triangle in pixels -> 5 px * 13.6 µm/px
    assert mt.nav_error_2d_um([100, 100], [103, 104]) == pytest.approx(68.0)


def test_depth_error_and_standoff():
    # ILM at row 500, tip at row 490: 10 px * 2.6 = 26 µm from the ILM
    assert mt.depth_error_um(500, 490) == pytest.approx(26.0)
    # with a 26 µm standoff the tip is exactly on target
    assert mt.depth_error_um(500, 490, standoff_um=26.0) == pytest.approx(0.0)


def test_l2():
    assert mt.l2_nav_error_um(3.0, 4.0) == pytest.approx(5.0)


def test_insertion_error_voxels():
    # 1 px wide (5.3), 2 px high (5.2), 1 slice (13.6)
    e = mt.insertion_error_um([10, 20], 5, [11, 22], 6)
    assert e == pytest.approx(math.sqrt(5.3**2 + 5.2**2 + 13.6**2))
    assert mt.insertion_depth_error_um(20, 22) == pytest.approx(5.2)


def test_rcm_error():
    tips = np.array([[0, 0, 0], [0, 0, 0]], float)
    dirs = np.array([[1, 0, 0], [0, 1, 0]], float)
    p = np.array([1e-3, 2e-6, 0])
    # first: needle along x passes 2 µm from p; second: along y, p is 1 mm off the axis
    assert np.allclose(mt.rcm_errors_um(tips, dirs, p), [2.0, 1000.0], atol=1e-6)


def test_ade_fde():
    axis = np.array([0, 0, -1.0])
    start = np.zeros(3)
    ideal = np.array([[0, 0, 0], [0, 0, -1e-4], [0, 0, -2e-4]])
    assert mt.ade_fde_um(ideal, start, axis, 2e-4) == pytest.approx((0.0, 0.0), abs=1e-9)
    off = ideal + np.array([3e-6, 0, 0])  # 3 µm lateral everywhere
    assert mt.ade_fde_um(off, start, axis, 2e-4) == pytest.approx((3.0, 3.0))
    # slow then fast along the axis is not a displacement; stopping 4 µm short is one at the end
    uneven = np.array([[0, 0, 0], [0, 0, -1e-5], [0, 0, -1.96e-4]])
    ade, fde = mt.ade_fde_um(uneven, start, axis, 2e-4)
    assert ade == pytest.approx(0.0, abs=1e-9) and fde == pytest.approx(4.0)
    with pytest.raises(ValueError):
        mt.ade_fde_um(ideal[:1], start, axis, 1e-4)


def test_ttest_distinguishes_and_handles_tiny_samples():
    rng = np.random.default_rng(0)
    a = rng.normal(20, 6, 30)
    b = rng.normal(59, 19, 10)
    r = mt.two_sided_ttest(a, b)
    assert r.p < 1e-4 and r.t < 0
    assert math.isnan(mt.two_sided_ttest([1.0], [2.0, 3.0]).p)
    assert mt.mean_std([1.0, 3.0, float("nan")]) == pytest.approx((2.0, math.sqrt(2)))


def test_goal_is_carried_into_the_recentred_volume():
    """The goal was clicked in a scan centred at x=300 px; the volume is centred 10 px further along the
    axis (the tip moved) and its 5 slices are 1 px apart across it.  Hand-worked: a 512-A-line scan
    with dx = (100, 0) spans x0 +- 100 px, so column c sits at x0 + (-1 + (2c + 1)/512) * 100."""
    goal = np.array([383.5, 600.0])  # t = -1 + 768/512 = 0.5 -> x = 350 in the microscope image
    slices = [(np.array([310.0, 200.0 + k - 2.0]), np.array([100.0, 0.0]), 512) for k in range(5)]
    g, expected = mt.goal_in_volume(goal, np.array([300.0, 200.0]), np.array([100.0, 0.0]), 512, slices)
    # x = 350 in the volume's frame: t = 0.4 -> c = (1.4 * 512 - 1) / 2 = 357.9; the row is unchanged
    assert g[0] == pytest.approx(357.9) and g[1] == 600.0
    assert expected == pytest.approx(2.0)  # the goal's line is the middle slice
    off = mt.goal_in_volume(goal, np.array([300.0, 200.5]), np.array([100.0, 0.0]), 512, slices)[1]
    assert off == pytest.approx(2.5)  # half a slice spacing across
    # the paper's case: the volume centred where the goal was clicked gives the goal back unchanged
    same = [(np.array([300.0, 200.0 + k - 2.0]), np.array([100.0, 0.0]), 512) for k in range(5)]
    g2, e2 = mt.goal_in_volume(goal, np.array([300.0, 200.0]), np.array([100.0, 0.0]), 512, same)
    assert g2[0] == pytest.approx(goal[0]) and e2 == pytest.approx(2.0)
