"""MPC with the remote centre of motion, closed loop on a kinematic plant with noise and one step of delay."""

from __future__ import annotations

import numpy as np
import pytest

from eyesurg.sim.plant import KinematicPlant
from services.robot.logic.kinematics import Kinematics, axis_offset
from services.robot.logic.mpc import MPCController
from services.robot.logic.settings import MPCSettings
from services.robot.logic.types import HalfSpace, MotionMode, MotionTarget

KIN = Kinematics()
Q0 = np.array([0.001, -0.002, 0.001, 0.05, -0.08])


def _setup(q0=Q0, rcm_depth=0.015):
    p0, d0 = KIN.tip(q0), KIN.needle_direction(q0)
    return p0, d0, p0 - rcm_depth * d0


def _run(
    target: MotionTarget, steps: int, settings: MPCSettings | None = None, seed: int = 1, q0=Q0, q_noise=(1e-6, 1e-5)
):
    s = settings or MPCSettings()
    mpc = MPCController(s, KIN)
    plant = KinematicPlant(q0, s.dt, delay_steps=1, q_noise=q_noise, actuation_noise=0.002, seed=seed)
    qs, outs = [], []
    for _ in range(steps):
        st = plant.measure()
        out = mpc.step(st.t, st.q, target)
        plant.apply(out.command.qdot)
        qs.append(plant.q.copy())
        outs.append(out)
    return np.array(qs), outs, mpc


def test_2mm_move_keeps_rcm_error_under_5um():
    p0, d0, rcm = _setup()
    goal = p0 + np.array([1.8e-3, 0.8e-3, 0.4e-3])
    assert np.linalg.norm(goal - p0) > 2e-3
    qs, outs, _ = _run(MotionTarget(MotionMode.MOVE, goal, rcm), 200)
    rcm_err = [KIN.rcm_error(q, rcm) for q in qs]
    assert max(rcm_err) < 5e-6
    assert np.linalg.norm(KIN.tip(qs[-1]) - goal) < 5e-6
    assert all(o.status in ("Solved", "AlmostSolved") for o in outs)
    # Bounds: joint velocity limits and tool-frame velocity boxes.
    s = MPCSettings()
    for _q, o in zip(qs, outs):
        assert np.all(np.abs(o.command.qdot) <= KIN.qd_max * (1 + 1e-6))
        nu = KIN.tool_twist_of(o.q_predicted, o.command.qdot)
        assert np.all(np.abs(nu[:3]) <= max(s.v_lateral_max_m_s, s.v_axial_max_m_s) * (1 + 1e-5) + 1e-9)
        assert np.all(np.abs(nu[3:]) <= s.w_max_rad_s * (1 + 1e-5) + 1e-9)


def test_acceleration_bound_in_tool_frame():
    p0, d0, rcm = _setup()
    s = MPCSettings()
    qs, outs, _ = _run(MotionTarget(MotionMode.MOVE, p0 + np.array([1e-3, -0.5e-3, 0.0]), rcm), 60, q_noise=(0, 0))
    nus = np.array([KIN.tool_twist_of(o.q_predicted, o.command.qdot) for o in outs])
    dnu = np.abs(np.diff(nus[:, :3], axis=0)) / s.dt
    assert dnu.max() <= s.a_max_m_s2 * 1.05  # frames rotate slightly between steps
    assert dnu.max() > 0.5 * s.a_max_m_s2  # the bound is actually reached in a fast start


def test_200um_insertion_stays_on_axis_and_keeps_rcm():
    p0, d0, rcm = _setup(rcm_depth=0.018)
    target = MotionTarget.along_line(MotionMode.INSERT, p0, d0, 200e-6, rcm, HalfSpace(d0, float(d0 @ p0) + 203e-6))
    qs, outs, _ = _run(target, 100, seed=2)
    tips = np.array([KIN.tip(q) for q in qs])
    assert max(KIN.rcm_error(q, rcm) for q in qs) < 5e-6
    assert max(np.linalg.norm(axis_offset(p, p0, d0)) for p in tips) < 5e-6
    along = (tips - p0) @ d0
    assert along.max() < 205e-6
    assert abs(along[-1] - 200e-6) < 5e-6
    speeds = np.linalg.norm(np.diff(tips, axis=0), axis=1) / MPCSettings().dt
    assert speeds.max() <= MPCSettings().insert_speed_m_s * 1.2  # insertion speed bound


def test_retract_moves_back_along_the_axis():
    p0, d0, rcm = _setup(rcm_depth=0.018)
    qs, _, _ = _run(MotionTarget.along_line(MotionMode.RETRACT, p0, -d0, 300e-6, rcm), 120, seed=4)
    tips = np.array([KIN.tip(q) for q in qs])
    assert abs((tips[-1] - p0) @ d0 + 300e-6) < 5e-6
    assert max(np.linalg.norm(axis_offset(p, p0, d0)) for p in tips) < 5e-6
    assert max(KIN.rcm_error(q, rcm) for q in qs) < 5e-6


def test_depth_half_space_is_not_crossed():
    p0, d0, rcm = _setup()
    plane = HalfSpace(np.array([0.0, 0.0, -1.0]), -(p0[2] - 100e-6))  # z >= z0 - 100 µm
    goal = p0 + np.array([0.3e-3, 0.0, -0.4e-3])
    qs, _, _ = _run(MotionTarget(MotionMode.MOVE, goal, rcm, depth_limit=plane), 120, seed=5)
    z = np.array([KIN.tip(q)[2] for q in qs])
    assert z.min() > p0[2] - 100e-6 - 3e-6
    assert z[-1] < p0[2] - 90e-6  # it does go as deep as it may


def test_without_rcm_the_direction_is_held():
    p0, d0, _ = _setup()
    qs, _, _ = _run(MotionTarget(MotionMode.MOVE, p0 + np.array([1e-3, 0.5e-3, 0.0]), None, direction=d0), 120)
    d_end = KIN.needle_direction(qs[-1])
    assert np.arccos(np.clip(d_end @ d0, -1, 1)) < 2e-3
    assert np.linalg.norm(KIN.tip(qs[-1]) - (p0 + np.array([1e-3, 0.5e-3, 0.0]))) < 5e-6


def test_failed_solves_fall_back_to_the_shifted_plan_then_stop():
    p0, d0, rcm = _setup()
    s = MPCSettings(max_fallback_steps=3)
    mpc = MPCController(s, KIN)
    target = MotionTarget(MotionMode.MOVE, p0 + np.array([1e-3, 0.0, 0.0]), rcm)
    q = Q0.copy()
    for k in range(10):
        out = mpc.step(k * s.dt, q, target)
        q = q + s.dt * out.command.qdot
    plan_u = mpc._plan_u.copy()
    real_solve = mpc._solve
    mpc._solve = lambda *a, **k: (None, ("InsufficientProgress", 0.0, 0))
    sources = []
    for k in range(10, 15):
        out = mpc.step(k * s.dt, q, target)
        sources.append((out.command.source, out.command.fallback_steps))
        if out.command.source == "fallback":
            u_si = plan_u[out.command.fallback_steps] * np.array([1e-3, 1e-3, 1e-3, 1.0, 1.0])  # QP units: mm/s
            expected = KIN.tool_twist_map(out.q_predicted) @ u_si
            np.testing.assert_allclose(out.command.qdot, KIN.scale_to_limits(expected)[0], atol=1e-12)
        q = q + s.dt * out.command.qdot
    assert sources[:3] == [("fallback", 1), ("fallback", 2), ("fallback", 3)]
    assert sources[3][0] == "stop" and sources[4][0] == "stop"
    assert np.all(out.command.qdot == 0)
    mpc._solve = real_solve
    out = mpc.step(15 * s.dt, q, target)
    assert out.command.source == "mpc" and out.command.fallback_steps == 0


def test_a_failed_first_solve_after_a_hold_stands_still_before_it_stops():
    """After a hold there is no plan to replay: a late first solve (a loaded CPU) is not an immediate
    "stop" (which the supervisor would answer with SOLVER_FAILED) but a zero-velocity fallback, counted like
    the others."""
    p0, d0, rcm = _setup()
    s = MPCSettings(max_fallback_steps=3)
    mpc = MPCController(s, KIN)
    target = MotionTarget(MotionMode.MOVE, p0 + np.array([1e-3, 0.0, 0.0]), rcm)
    q = Q0.copy()
    for k in range(5):
        q = q + s.dt * mpc.step(k * s.dt, q, target).command.qdot
    mpc.idle(np.zeros(5))  # a held cycle drops the plan
    real_solve = mpc._solve
    mpc._solve = lambda *a, **k: (None, ("SolveTimeLimitReached (late)", 0.02, 5))
    outs = [mpc.step((6 + k) * s.dt, q, target) for k in range(4)]
    assert [(o.command.source, o.command.fallback_steps) for o in outs[:3]] == [
        ("fallback", 1),
        ("fallback", 2),
        ("fallback", 3),
    ]
    assert all(np.all(o.command.qdot == 0) for o in outs)
    assert outs[3].command.source == "stop"
    mpc._solve = real_solve
    out = mpc.step(10 * s.dt, q, target)
    assert out.command.source == "mpc" and np.any(out.command.qdot != 0)


def test_mpc_is_deterministic():
    p0, d0, rcm = _setup()
    target = MotionTarget(MotionMode.MOVE, p0 + np.array([0.5e-3, 0.2e-3, -0.1e-3]), rcm)
    a, oa, _ = _run(target, 30, seed=9)
    b, ob, _ = _run(target, 30, seed=9)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.array([o.command.qdot for o in oa]), np.array([o.command.qdot for o in ob]))


@pytest.mark.parametrize("horizon", [15, 20])
def test_horizons_in_the_workable_range_track(horizon):
    p0, d0, rcm = _setup()
    goal = p0 + np.array([-0.6e-3, 0.4e-3, 0.2e-3])
    qs, outs, _ = _run(MotionTarget(MotionMode.MOVE, goal, rcm), 110, MPCSettings(horizon=horizon), seed=3)
    assert outs[0].plan_m.shape == (horizon, 3)
    assert np.linalg.norm(KIN.tip(qs[-1]) - goal) < 5e-6
    assert max(KIN.rcm_error(q, rcm) for q in qs) < 5e-6


@pytest.mark.parametrize("offset", [30e-6, 300e-6])
def test_a_large_rcm_error_is_corrected_not_deadlocked(offset):
    """From rest the rate limits cannot follow the contraction; the elastic equality still converges."""
    from services.robot.logic.kinematics import perpendicular_basis

    p0, d0, rcm = _setup()
    rcm_off = rcm + perpendicular_basis(d0)[:, 0] * offset
    qs, outs, _ = _run(MotionTarget(MotionMode.MOVE, p0, rcm_off), 60)
    err = np.array([KIN.rcm_error(q, rcm_off) for q in qs])
    assert all(o.command.source == "mpc" for o in outs)
    assert np.all(np.diff(err[:10]) < 0)  # shrinking from the first step
    assert err[-20:].max() < 2e-6


def test_insertion_started_off_its_line_converges_onto_it():
    p0, d0, rcm = _setup(rcm_depth=0.018)
    from services.robot.logic.kinematics import perpendicular_basis

    origin = p0 + perpendicular_basis(d0)[:, 1] * 20e-6  # the line passes 20 µm beside the tip
    qs, outs, _ = _run(MotionTarget.along_line(MotionMode.INSERT, origin, d0, 150e-6, rcm), 100, seed=6)
    tips = np.array([KIN.tip(q) for q in qs])
    off = np.array([np.linalg.norm(axis_offset(p, origin, d0)) for p in tips])
    assert all(o.command.source == "mpc" for o in outs)
    assert off[-30:].max() < 2e-6


def test_a_late_solve_counts_as_failed():
    p0, d0, rcm = _setup()
    mpc = MPCController(MPCSettings(solve_time_limit_s=1e-9), KIN)  # no solve can be this fast
    target = MotionTarget(MotionMode.MOVE, p0 + np.array([1e-3, 0.0, 0.0]), rcm)
    out = mpc.step(0.0, Q0, target)
    assert out.command.source == "fallback" and "MaxTime" in out.status  # nothing planned yet: stand still
    assert np.all(out.command.qdot == 0)
    for k in range(1, mpc.s.max_fallback_steps + 1):
        out = mpc.step(k * mpc.s.dt, Q0, target)
    assert out.command.source == "stop" and np.all(out.command.qdot == 0)


def test_lateness_is_each_solves_own_time_not_the_solvers_setup():
    """A solve is late by the time it took, on the controller's clock: Clarabel's own ``solve_time`` adds the
    setup of the solver's construction, so a solver built while the machine was busy would make every later
    solve read as late (in live soaks: SOLVER_FAILED on solves of 2 ms that Clarabel reported as 16 ms)."""
    p0, d0, rcm = _setup()
    target = MotionTarget(MotionMode.MOVE, p0 + np.array([1e-3, 0.0, 0.0]), rcm)
    ticks = iter(np.arange(0.0, 100.0, 0.010))  # each clock read 10 ms after the last: every solve takes 10 ms
    mpc = MPCController(MPCSettings(solve_time_limit_s=0.016), KIN, clock=lambda: float(next(ticks)))
    outs = [mpc.step(k * mpc.s.dt, Q0, target) for k in range(3)]
    assert all(o.command.source == "mpc" and o.solve_time_s == pytest.approx(0.010) for o in outs)
    slow = iter(np.arange(0.0, 100.0, 0.020))
    mpc = MPCController(MPCSettings(solve_time_limit_s=0.016), KIN, clock=lambda: float(next(slow)))
    out = mpc.step(0.0, Q0, target)
    assert out.command.source == "fallback" and "(late)" in out.status
