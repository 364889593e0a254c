"""Detections that contradict the robot's motion are not trusted; a reported zoom is followed."""

from __future__ import annotations

import numpy as np
import pytest

from services.robot.logic.motion_check import MotionCheck
from services.robot.logic.servo import BroydenJacobian
from services.robot.logic.settings import MotionCheckSettings
from shared import zoom

SCALE = 1.0 / 13.6e-6  # px per m at the nominal zoom


def test_a_jump_the_robot_did_not_make_is_refused_at_any_camera_rotation():
    for angle in np.linspace(0.0, 2 * np.pi, 7):
        c, s = np.cos(angle), np.sin(angle)
        J = SCALE * np.array([[c, -s], [s, c]]) @ np.diag([1.0, -1.0 if angle > 3 else 1.0])  # mirrored, too
        mc = MotionCheck()
        p = np.zeros(3)
        tip = np.array([300.0, 200.0])
        for k in range(30):  # the robot moves 30 µm per frame; the image follows through J
            p = p + np.array([30e-6, 10e-6, 0.0])
            tip = tip + J @ np.array([30e-6, 10e-6])
            assert mc.check(tip, p, k / 30.0) is None
        false = tip + np.array([70.0, -40.0])  # the optic disc's rim, 80 px away
        why = mc.check(false, p, 1.0)
        assert why is not None and "jumped" in why
        assert mc.check(tip + J @ np.array([30e-6, 0.0]), p + [30e-6, 0, 0], 1.03) is None  # the true one again


def test_alternating_false_detections_never_become_the_reference_but_a_consistent_run_does():
    s = MotionCheckSettings()
    mc = MotionCheck(s)
    p = np.zeros(3)
    tip, false = np.array([300.0, 200.0]), np.array([400.0, 300.0])
    assert mc.check(tip, p, 0.0) is None
    t = 0.0
    for _ in range(10):  # true, false, true, false ...: the false ones stay refused
        t += 1 / 30
        assert mc.check(false, p, t) is not None
        t += 1 / 30
        assert mc.check(tip, p, t) is None
    verdicts = []
    for _ in range(s.reacquire_frames):  # the needle really is elsewhere now (the microscope moved)
        t += 1 / 30
        verdicts.append(mc.check(false, p, t))
    assert all(v is not None for v in verdicts[:-1]) and verdicts[-1] is None
    assert mc.check(false + 1.0, p, t + 1 / 30) is None and mc.reacquired == 1


def test_the_eye_may_drift_under_a_still_needle():
    mc = MotionCheck()
    p = np.zeros(3)
    assert mc.check(np.array([300.0, 200.0]), p, 0.0) is None
    assert mc.check(np.array([335.0, 200.0]), p, 1.0) is None  # 35 px in 1 s: floor + drift allow 55


def test_a_reported_zoom_moves_the_reference():
    mc = MotionCheck()
    p = np.zeros(3)
    tip = np.array([500.0, 400.0])
    assert mc.check(tip, p, 0.0) is None
    c = zoom.image_centre(640, 480)
    mc.set_zoom(1.5, 1.5, c)
    assert mc.check(zoom.rescale(tip, 1.5, c), p, 0.03) is None  # 1.5x further out: 135 px, explained


def test_broyden_rescale_keeps_the_jacobian_right_after_a_zoom():
    b = BroydenJacobian(J0=SCALE * np.eye(2))
    b.observe(np.array([300.0, 200.0]), np.zeros(3))
    b.rescale(1.3)
    np.testing.assert_allclose(b.J, 1.3 * SCALE * np.eye(2))
    assert not b.observe(np.array([500.0, 200.0]), np.array([1e-4, 0, 0]))  # the anchor at the old zoom is gone


@pytest.mark.parametrize("late_cycles", [0, 25])  # 25: a zoom estimated from the images, reported 0.5 s late
def test_a_reported_zoom_during_navigation_keeps_the_goal_on_its_retinal_point(late_cycles):
    from scipy.optimize import least_squares
    from test_robot_workflow import GOAL_PX

    from services.robot.logic.workflow import TaskState

    w, seen = _navigating_world(seed=5, steps=60, magnification=1.0)
    before = w.cam.scale_px_per_m
    J_before = w.loop.workflow.servo.jacobian.J.copy()
    w.cam.scale_px_per_m = 1.3 * before
    for _ in range(late_cycles):
        w.step()
    J_late = w.loop.workflow.servo.jacobian.J.copy()
    seen["magnification"] = 1.3
    w.step()
    w.step()
    if not late_cycles:
        np.testing.assert_allclose(w.loop.workflow.servo.jacobian.J, 1.3 * J_before, rtol=1e-9)  # at once
    else:
        np.testing.assert_allclose(w.loop.workflow.servo.jacobian.J, 1.3 * J_late, rtol=0.05)
    assert any(e.kind == "zoom" for e in w.events)
    w.run_until(TaskState.WAIT_BSCAN_GOAL, 1500)
    w.cam.scale_px_per_m = before  # where the clicked pixel pointed before the zoom, at the hover height
    z = float(w.plant.tip[2])
    goal_xy = least_squares(lambda xy: w.cam.project(np.array([xy[0], xy[1], z])) - GOAL_PX, w.plant.tip[:2]).x
    miss_um = float(np.linalg.norm(w.plant.tip[:2] - goal_xy)) * 1e6
    assert miss_um < 10.0, f"tip {miss_um:.1f} µm from the clicked retinal point"


def _start_navigating(w):
    """Confirm the entry, click the microscope goal and start: the World navigates from its next step."""
    from test_robot_workflow import GOAL_PX, cmd

    from services.robot.logic.types import CommandKind as K

    t = lambda: w.plant.t  # noqa: E731
    w.step([cmd(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, t(), GOAL_PX)])
    w.step([cmd(K.START, t())])


def _navigating_world(seed=7, steps=40, **seen):
    """A World navigating for ``steps`` cycles; ``seen`` (a dict, changed by the test) overrides fields of
    each microscope detection from then on (e.g. ``confidence`` for a glare, ``magnification`` for a zoom)."""
    from test_robot_workflow import World

    w = World(seed=seed)
    sense = w.sense

    def sense_overridden():
        det, b = sense()
        if seen and det is not None:
            det = det.__class__(**{**det.__dict__, **seen})
        return det, b

    w.sense = sense_overridden
    _start_navigating(w)
    for _ in range(steps):
        w.step()
    return w, seen


def test_a_lost_microscope_needle_is_looked_for_again_before_asking_the_operator():
    from services.robot.logic.types import MotionMode
    from services.robot.logic.workflow import NavPhase, TaskState

    w, seen = _navigating_world()
    nav = w.loop.workflow.nav
    seen["confidence"] = 0.1  # a glare: the network sees something, not confidently
    trace, started = [], None
    for _ in range(200):  # up to 4 s without a trusted detection
        out = w.step()
        if started is None and out.workflow.phase == "recover":
            started = (w.loop.workflow.core.p.copy(), w.loop.workflow.core.d.copy(), nav.seen_well_xy.copy())
        if started is not None:
            trace.append((out.workflow.target.mode, w.plant.tip.copy(), nav.recovery.backed))
        assert out.workflow.state is TaskState.NAVIGATE, out.workflow.message
        if trace and trace[-1][0] is MotionMode.HOLD:
            break
    modes = [m for m, _, _ in trace]
    assert modes[0] is MotionMode.RETRACT and modes[-1] is MotionMode.HOLD and not w.stops
    assert np.allclose(out.command.qdot, 0.0)  # standing still while it looks: no deeper motion on an old B-scan
    p0, d0, seen_well = started
    backed = next(p for _, p, b in trace if b)  # where the back-off ended
    back = float((p0 - backed) @ d0)
    off_axis = float(np.linalg.norm((p0 - backed) - back * d0))
    assert back > 50e-6 and off_axis < 10e-6 and backed[2] > p0[2]  # straight back along the axis, up
    # Then rising a little, never lower, back to where the microscope last saw the needle confidently.
    assert nav.recovery.retrace_end is not None and np.linalg.norm(seen_well - p0[:2]) > 50e-6
    assert min(p[2] for _, p, b in trace if b) > backed[2] - 2e-6
    # ... ending at most an overshoot past it (never settling back, which would be deeper along a rising line).
    from services.robot.logic.workflow_recovery import RECOVER_OVERSHOOT_M

    assert np.linalg.norm(w.plant.tip[:2] - seen_well) < 2 * RECOVER_OVERSHOOT_M + 5e-6
    assert not out.workflow.requires_microscope
    del seen["confidence"]
    for _ in range(20):
        out = w.step()
    assert out.workflow.state is TaskState.NAVIGATE and nav.phase is not NavPhase.RECOVER
    assert out.workflow.recoveries.get("microscope_backoff") == 1


def test_a_needle_lost_where_it_was_last_seen_well_backs_off_only():
    from services.robot.logic.types import MotionMode

    w, seen = _navigating_world(steps=120)  # aligned by now: the last confident detection is where it stands
    seen["confidence"] = 0.1
    modes = []
    for _ in range(150):
        out = w.step()
        if out.workflow.phase == "recover":
            modes.append(out.workflow.target.mode)
    assert modes and modes[-1] is MotionMode.HOLD and w.loop.workflow.nav.recovery.retrace_end is None and not w.stops


def test_a_needle_that_stays_lost_pauses_after_looking_again():
    from services.robot.logic.workflow import TaskState

    w, seen = _navigating_world()
    seen["confidence"] = 0.1  # a glare: the network sees something, not confidently
    s = w.settings.workflow.navigation
    for _ in range(int((s.recover_timeout_s + s.recover_retrace_s + 2.0) / w.dt)):
        out = w.step()
        if out.workflow.state is TaskState.PAUSED:
            break
    assert out.workflow.state is TaskState.PAUSED and "looked again" in out.workflow.message


def test_a_run_that_stands_still_while_the_robot_moves_is_no_needle_at_any_camera_rotation():
    s = MotionCheckSettings()
    for angle in (0.0, 2.0, 4.5):
        c, si = np.cos(angle), np.sin(angle)
        J = SCALE * np.array([[c, -si], [si, c]]) @ np.diag([1.0, -1.0 if angle > 3 else 1.0])
        mc = MotionCheck(s)
        p, tip, t = np.zeros(3), np.array([300.0, 200.0]), 0.0
        assert mc.check(tip, p, t) is None
        glare = tip + np.array([-20.0, 70.0])  # a bright spot beside the optic disc: it never moves
        verdicts = []
        for k in range(3 * s.reacquire_frames):  # the robot moves the needle back: 50 µm of XY per frame
            p, t = p + np.array([-50e-6, 0.0, 15e-6]), t + 0.1
            verdicts.append(mc.check(glare + 0.5 * (-1) ** k, p, t))
        assert all(v is not None for v in verdicts) and mc.reacquired == 0
        assert any("stood still" in v for v in verdicts)
        for _ in range(2 * s.reacquire_frames):  # the robot stands still now: the spot is still no needle
            t += 0.1
            why = mc.check(glare, p, t)
            assert why is not None and "stood still" in why
        moved = tip + J @ (p[:2] - 0.0)
        assert mc.check(moved, p, t + 0.1) is None  # the needle where the robot's motion put it


def test_a_needle_seen_anew_that_moves_with_the_robot_is_reacquired():
    mc = MotionCheck()
    p, t = np.zeros(3), 0.0
    assert mc.check(np.array([300.0, 200.0]), p, t) is None
    tip = np.array([420.0, 260.0])  # the microscope moved: the needle is elsewhere, and moves with the robot
    verdicts = []
    for _ in range(MotionCheckSettings().reacquire_frames):
        p, t = p + np.array([20e-6, 0.0, 0.0]), t + 0.1
        tip = tip + SCALE * np.array([20e-6, 0.0])
        verdicts.append(mc.check(tip, p, t))
    assert verdicts[-1] is None and mc.reacquired == 1


def test_a_reference_that_stands_still_while_the_robot_moves_is_forgotten():
    mc = MotionCheck()
    p, t = np.zeros(3), 0.0
    glare = np.array([300.0, 294.0])
    assert mc.check(glare, p, t) is None  # taken for the needle: nothing contradicted it yet
    p, t = p + np.array([150e-6, 0.0, 0.0]), t + 0.3  # the robot moved the needle ~11 px
    why = mc.check(glare + 0.5, p, t)
    assert why is not None and "stood still" in why
    assert mc.check(glare - 0.5, p, t + 0.1) is not None  # the spot stays refused, the robot still now
    needle = np.array([330.0, 222.0])
    assert mc.check(needle, p, t + 0.2) is None  # the next detection elsewhere is the reference


def _glare_world(seed=7):
    """A World whose microscope net reports a glare spot 60 px below the tip, at confidence 0.6, once the tip has
    moved 100 µm from its start, until the tip is back within 40 µm of where it was last seen well (once: the
    needle's next approach passes elsewhere); B-scans planned at that spot miss the needle (the OCT follows the
    microscope)."""
    from test_robot_workflow import World

    w = World(seed=seed)
    sense = w.sense
    state = {"on": False, "start": w.plant.tip[:2].copy(), "spot": None, "done": False}

    def sense_glare():
        det, b = sense()
        nav = w.loop.workflow.nav
        xy = w.plant.tip[:2]
        if not state["on"] and not state["done"] and np.linalg.norm(xy - state["start"]) > 100e-6:
            state["on"] = True
            state["spot"] = np.asarray(w.cam.project(w.plant.tip), float) + [0.0, 60.0]
        if state["on"] and nav.seen_well_xy is not None and np.linalg.norm(xy - nav.seen_well_xy) < 40e-6:
            if nav.phase is not None and nav.phase.value == "recover":
                state["on"], state["done"] = False, True  # back where the net saw it well: it sees the needle
        if state["on"]:
            if det is not None:
                det = det.__class__(**{**det.__dict__, "tip_px": state["spot"].copy(), "confidence": 0.6})
            if b is not None:
                b = b.__class__(**{**b.__dict__, "tip_px": None, "base_px": None})
        return det, b

    w.sense = sense_glare
    _start_navigating(w)
    return w, state


def test_a_glare_taken_for_the_needle_is_found_out_by_moving_the_needle():
    """The net jumps to a glare spot 60 px off (refused), and B-scans planned there miss the needle.  Before any
    pause the needle backs off and moves back to where it was last seen well; the spot does not move with it, so
    it is no needle, and the needle seen there resumes the alignment."""
    from services.robot.logic.workflow import TaskState

    w, state = _glare_world()
    went_on, paused = False, []
    for _ in range(int(15.0 / w.dt)):
        out = w.step()
        if out.workflow.state is TaskState.PAUSED:
            paused.append(out.workflow.message)
            break
        if out.workflow.state is not TaskState.NAVIGATE:
            break
        went_on = went_on or (not state["on"] and out.workflow.recoveries.get("microscope_backoff", 0) >= 1)
    assert not paused and not w.stops, (paused, w.stops)
    assert out.workflow.recoveries.get("microscope_backoff", 0) >= 1 and went_on
    assert w.loop.workflow.trust.motion.rejected > 0


def _started_under_a_glare(clear_beyond_m: float):
    """A World whose microscope sees only a glare (confidence 0.1) while the tip is within
    ``clear_beyond_m`` (XY) of where it stood when navigation was started, and the needle beyond."""
    from test_robot_workflow import World

    w = World(seed=7)
    sense = w.sense
    start_xy = w.plant.tip[:2].copy()

    def glare_at_the_start():
        det, b = sense()
        if det is not None and np.linalg.norm(w.plant.tip[:2] - start_xy) < clear_beyond_m:
            det = det.__class__(**{**det.__dict__, "confidence": 0.1, "base_confidence": 0.9})
        return det, b

    w.sense = glare_at_the_start
    for _ in range(5):
        w.step()
    _start_navigating(w)
    return w, start_xy


def test_a_start_under_a_glare_looks_around_for_the_needle_then_navigates():
    from services.robot.logic.workflow import NavPhase, TaskState

    w, start_xy = _started_under_a_glare(clear_beyond_m=150e-6)
    wf = w.loop.workflow
    assert wf.state is TaskState.NAVIGATE and wf.nav.phase is NavPhase.RECOVER, wf.core.message
    z0, lowest = float(w.plant.tip[2]), np.inf
    for _ in range(200):
        out = w.step()
        assert out.workflow.state is TaskState.NAVIGATE, out.workflow.message
        if wf.nav.phase is not NavPhase.RECOVER:
            break
        lowest = min(lowest, float(w.plant.tip[2]))
    assert wf.nav.phase is not NavPhase.RECOVER and np.linalg.norm(w.plant.tip[:2] - start_xy) > 150e-6
    assert lowest > z0 - 2e-6 and not w.stops  # it looked from higher up, never lower than the start
    assert out.workflow.recoveries.get("microscope_search") == 1
    for _ in range(40):
        out = w.step()
    assert out.workflow.state is TaskState.NAVIGATE and wf.nav.phase is not NavPhase.RECOVER


def test_a_needle_not_seen_from_any_search_point_pauses_and_says_where_it_looked():
    from services.robot.logic.workflow import TaskState

    w, _ = _started_under_a_glare(clear_beyond_m=1.0)
    nav = w.settings.workflow.navigation
    budget = len(nav.search_offsets_m) * (nav.search_leg_s + nav.search_look_s) + 2.0
    rec, legs = w.loop.workflow.nav.recovery, {}
    for _ in range(int(budget / w.dt)):
        out = w.step()
        if rec.search_points is not None:
            legs[tuple(rec.retrace_end)] = rec.retrace.copy()
        if out.workflow.state is TaskState.PAUSED:
            break
    assert out.workflow.state is TaskState.PAUSED and "looked for it from 8 points" in out.workflow.message
    assert not w.stops
    # every leg climbs, also between two points as high: a level move dips the tip by pivoting about the RCM
    assert len(legs) == 8 and all(v[2] >= nav.recover_retrace_rise * np.hypot(v[0], v[1]) - 1e-9 for v in legs.values())
    from test_robot_workflow import cmd

    from services.robot.logic.types import CommandKind as K

    reply = w.loop.workflow.handle(cmd(K.RESUME, w.plant.t))
    assert not reply.accepted and "cannot resume" in reply.message  # the glare is still all it sees


def test_a_tip_placed_from_the_base_steers_but_is_never_learned_from_nor_taken_as_aligned():
    from services.robot.logic.workflow import NavPhase

    w, seen = _navigating_world(steps=0, estimated=True)
    wf = w.loop.workflow
    J0 = wf.servo.jacobian.J.copy()
    tip0 = w.plant.tip[:2].copy()
    errors = []
    for _ in range(150):
        w.step()
        assert wf.nav.phase is not NavPhase.LOWER
        if wf.nav.err_px is not None:
            errors.append(wf.nav.err_px)
    np.testing.assert_array_equal(wf.servo.jacobian.J, J0)
    assert np.linalg.norm(w.plant.tip[:2] - tip0) > 50e-6 and errors[-1] < 0.2 * errors[0]  # it steered to the goal
    del seen["estimated"]
    phases = []
    for _ in range(200):
        w.step()
        phases.append(wf.nav.phase)
    assert NavPhase.LOWER in phases  # tips it saw confirmed the alignment
