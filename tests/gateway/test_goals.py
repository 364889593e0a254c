"""Goal checks (pure): inside the image, between ILM and RPE, on the needle axis ahead of the tip.

The B-scan rules are the robot's (``shared.goals``): the gateway must refuse exactly what the robot's
workflow refuses on the same B-scan.
"""

from __future__ import annotations

import numpy as np
import pytest
from gw_support import perception

from services.gateway.goals import axis_offset_m, check_bscan_goal, check_microscope_goal, layer_rows
from services.robot.logic.types import CommandKind, OperatorCommand, RobotState
from services.robot.logic.workflow import TaskState, Workflow
from services.robot.node import to_bscan
from shared.goals import GOAL_AXIS_TOL_M, GOAL_MIN_ABOVE_RPE_M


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
    assert layer_rows(p, 511.2)[0] == 200.0
    # An unsegmented column (the needle's shadow) is fitted from the segmented ones nearby.
    assert layer_rows(p, 10.2)[0] == pytest.approx(100 + 100 * 10 / 511, abs=1e-3)
    assert layer_rows(p, -5.0) is None  # outside the B-scan
    p.layer_valid[:60] = False  # a shadow wider than the fit reaches
    assert layer_rows(p, 10.0) is None


def test_axis_offset_in_metres_with_anisotropic_pixels():
    p = perception(tip=(100.0, 100.0), base=(0.0, 100.0))  # horizontal needle
    p.geometry.aline_spacing_m, p.geometry.depth_spacing_m = 5.3e-6, 2.6e-6
    perp, along = axis_offset_m(p, [150.0, 110.0])
    assert np.isclose(perp, 10 * 2.6e-6) and np.isclose(along, 50 * 5.3e-6)


def test_bscan_goal_rules():
    assert (GOAL_AXIS_TOL_M, GOAL_MIN_ABOVE_RPE_M) == (30e-6, 18e-6)  # the robot's values
    p = perception()  # ILM 300, RPE 500, axis through (100,150) and (200,250), 2.6 µm pixels
    assert check_bscan_goal([260.0, 310.0], p, 512, 1024).ok
    assert check_bscan_goal([240.0, 290.0], p, 512, 1024).code == "above_ilm"
    assert check_bscan_goal([240.0, 300.0], p, 512, 1024).code == "above_ilm"  # on the ILM is not under it
    assert check_bscan_goal([350.0, 500.0], p, 512, 1024).code == "below_rpe"
    # On the axis 5 px (13 µm) above the RPE: fine without a floor, refused with the robot's 18 µm floor.
    assert check_bscan_goal([445.0, 495.0], p, 512, 1024, min_above_rpe_m=0.0).ok
    v = check_bscan_goal([445.0, 495.0], p, 512, 1024)
    assert v.code == "near_rpe" and "13 µm above the RPE" in v.message and "at least 18 µm" in v.message
    assert check_bscan_goal([440.0, 490.0], p, 512, 1024).ok  # 26 µm
    assert check_bscan_goal([400.0, 350.0], p, 512, 1024).code == "off_axis"
    # 10 px (26 µm) off the axis passes the robot's 30 µm tolerance and fails with 20 µm.
    off = [260.0 + 5 * 2**0.5, 310.0 - 5 * 2**0.5]
    assert check_bscan_goal(off, p, 512, 1024).ok
    assert check_bscan_goal(off, p, 512, 1024, axis_tolerance_m=20e-6).code == "off_axis"
    # 12 px (31 µm) off the axis: beyond the robot's tolerance.
    off = [260.0 + 6 * 2**0.5, 310.0 - 6 * 2**0.5]
    v = check_bscan_goal(off, p, 512, 1024)
    assert v.code == "off_axis" and "31 µm off the needle axis (at most 30 µm)" in v.message
    # On the axis line but behind the tip.
    p2 = perception(tip=(200.0, 400.0), base=(100.0, 300.0))
    v = check_bscan_goal([150.0, 350.0], p2, 512, 1024)
    assert v.code == "off_axis" and "behind" in v.message
    assert check_bscan_goal([10.0, 10.0], None, 512, 1024).code == "no_perception"
    assert check_bscan_goal([512.0, 10.0], p, 512, 1024).code == "outside_image"


def test_bscan_goal_in_the_needles_shadow_uses_the_fitted_layers():
    p = perception()
    p.layer_valid[250:270] = False  # shadowed under the tip: the robot fits across from the lit A-lines
    assert check_bscan_goal([260.0, 310.0], p, 512, 1024).ok
    p.layer_valid[200:320] = False  # too wide to fit across
    v = check_bscan_goal([260.0, 310.0], p, 512, 1024)
    assert v.code == "no_layers" and "column 260" in v.message


def test_untrusted_needle_is_no_axis_to_check():
    p = perception()
    p.tool_confidence = 0.2  # below shared.trust.MIN_CONFIDENCE: the robot does not act on it
    v = check_bscan_goal([260.0, 310.0], p, 512, 1024)
    assert v.code == "no_tool" and "confidence 0.20 < 0.30" in v.message
    p = perception(tip=(600.0, 250.0))  # a tip outside the B-scan is no detection
    assert check_bscan_goal([260.0, 310.0], p, 512, 1024).code == "no_tool"


def _robot_accepts(msg, px) -> tuple[bool, str]:
    """The robot's workflow, waiting for the B-scan goal, on the same perception."""
    wf = Workflow()
    b = to_bscan(msg, 1.0)
    wf.step(1.0, RobotState(1.0, np.zeros(5)), bscan=b)
    wf.state = TaskState.WAIT_BSCAN_GOAL
    reply = wf.handle(OperatorCommand(CommandKind.BSCAN_GOAL, 1.0, (float(px[0]), float(px[1]))))
    return reply.accepted, reply.message


def test_gateway_refuses_exactly_what_the_robot_refuses():
    rng = np.random.default_rng(3)
    agreed = {True: 0, False: 0}
    for _ in range(40):
        tip = (rng.uniform(50, 450), rng.uniform(100, 400))
        ang = rng.uniform(0.3, 1.3)
        base = (tip[0] - 60 * np.cos(ang), tip[1] - 60 * np.sin(ang))
        p = perception(ilm=rng.uniform(150, 450), rpe=0.0, tip=tip, base=base)
        p.rpe_row = (p.ilm_row + rng.uniform(20, 150)).astype(np.float32)
        p.ilm_row += np.linspace(0, rng.uniform(-30, 30), 512).astype(np.float32)
        p.geometry.aline_spacing_m = float(rng.choice([2.6e-6, 5.3e-6]))
        c0 = int(tip[0])
        p.layer_valid[max(0, c0 - int(rng.integers(0, 40))) : c0 + int(rng.integers(0, 40))] = False
        p.tool_confidence = float(rng.choice([0.9, 0.9, 0.25]))
        for _ in range(25):
            s = rng.uniform(-20, 150)
            px = (tip[0] + s * np.cos(ang) + rng.normal(0, 6), tip[1] + s * np.sin(ang) + rng.normal(0, 6))
            if not (0 <= px[0] < 512 and 0 <= px[1] < 1024):
                continue
            gateway = check_bscan_goal(list(px), p, 512, 1024)
            robot, why = _robot_accepts(p, px)
            assert gateway.ok == robot, (px, gateway, why)
            agreed[robot] += 1
    assert agreed[True] > 20 and agreed[False] > 100, agreed
