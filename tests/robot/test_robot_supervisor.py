"""Every supervisor rule, one at a time."""

from __future__ import annotations

import numpy as np
import pytest

from eyesurg.sim.plant import PlanarRetina
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.settings import SupervisorSettings
from services.robot.logic.supervisor import Supervisor, SupervisorContext
from services.robot.logic.types import JointVelocityCommand, MicroscopeDetection, RobotState, StopCode

KIN = Kinematics()
Q0 = np.array([0.0, 0.0, 0.0, 0.03, -0.05])
P0, D0 = KIN.tip(Q0), KIN.needle_direction(Q0)
RCM = P0 - 0.015 * D0
T = 10.0
DT = 0.02


def _retina_below(gap_m: float) -> PlanarRetina:
    """A flat retina whose ILM is ``gap_m`` below the tip."""
    return PlanarRetina(z_ilm0=P0[2] - gap_m, slope=np.zeros(2))


def _bscan(gap_m: float, received_t: float = T, latency_s: float = 0.0, q=Q0):
    b = _retina_below(gap_m).perceive(KIN.tip(q), KIN.needle_direction(q), received_t)
    return b if latency_s == 0.0 else type(b)(**{**b.__dict__, "latency_s": latency_s})


def _ctx(t=T, q=Q0, bscan=None, detection=None, robot_t=None, **kw):
    return SupervisorContext(
        t=t,
        robot=RobotState(t if robot_t is None else robot_t, q),
        p_rcm=kw.pop("p_rcm", RCM),
        bscan=bscan,
        detection=detection,
        **kw,
    )


def _along_axis(speed: float, q=Q0) -> np.ndarray:
    """Joint velocities moving the tip along the needle axis (keeps the RCM)."""
    return KIN.joint_velocities(speed * KIN.needle_direction(q), np.zeros(3), q)


def _cmd(qdot, t=T, **kw):
    return JointVelocityCommand(t, np.asarray(qdot, float), **kw)


def _sup(**kw) -> Supervisor:
    return Supervisor(SupervisorSettings(**kw), KIN)


def test_safe_command_passes_unchanged():
    sup = _sup()
    qdot = _along_axis(-0.2e-3)  # backing out: shallower, no B-scan needed
    safe, stop = sup.check(_cmd(qdot), _ctx())
    assert stop is None
    np.testing.assert_allclose(safe.qdot, qdot)
    assert safe.clamped == ()


def test_estop_latches_until_reset():
    sup = _sup()
    sup.estop(T, "operator pressed the pedal")
    for k in range(3):
        safe, stop = sup.check(_cmd(_along_axis(-1e-4), t=T + k), _ctx(t=T + k))
        assert stop is not None and stop.code is StopCode.ESTOP and stop.latched
        assert np.all(safe.qdot == 0)
        assert "reset" in stop.message
    assert sup.reset(T + 5)
    safe, stop = sup.check(_cmd(_along_axis(-1e-4), t=T + 5), _ctx(t=T + 5))
    assert stop is None and np.any(safe.qdot != 0)


def test_missing_invalid_and_late_commands_stop():
    sup = _sup(command_timeout_s=0.1)
    assert sup.check(None, _ctx())[1].code is StopCode.NO_COMMAND
    assert sup.check(_cmd([np.nan, 0, 0, 0, 0]), _ctx())[1].code is StopCode.INVALID_COMMAND
    stop = sup.check(_cmd(np.zeros(5), t=T - 0.2), _ctx())[1]
    assert stop.code is StopCode.COMMAND_TIMEOUT and "200 ms" in stop.message


def test_solver_failure_stops_after_the_fallback_budget():
    sup = _sup(max_fallback_steps=3)
    assert sup.check(_cmd(np.zeros(5), source="fallback", fallback_steps=3), _ctx())[1] is None
    assert sup.check(_cmd(np.zeros(5), source="fallback", fallback_steps=4), _ctx())[1].code is StopCode.SOLVER_FAILED
    assert sup.check(_cmd(np.zeros(5), source="stop", fallback_steps=4), _ctx())[1].code is StopCode.SOLVER_FAILED


def test_stale_robot_state_stops():
    stop = _sup(robot_state_timeout_s=0.1).check(_cmd(np.zeros(5)), _ctx(robot_t=T - 0.3))[1]
    assert stop.code is StopCode.ROBOT_STATE_STALE


def test_velocity_clamps_scale_uniformly():
    sup = _sup(qdd_max=(1.0,) * 5)
    qdot = _along_axis(-20e-3)  # 20 mm/s: far over every limit
    safe, stop = sup.check(_cmd(qdot), _ctx())
    assert stop is None
    assert "joint_velocity" in safe.clamped or "tip_speed" in safe.clamped
    assert np.all(np.abs(safe.qdot) <= KIN.qd_max + 1e-12)
    assert np.linalg.norm(KIN.tip_velocity(Q0, safe.qdot)) <= 2e-3 + 1e-12
    # Uniform scaling: same direction.
    cos = safe.qdot @ qdot / np.linalg.norm(safe.qdot) / np.linalg.norm(qdot)
    assert cos == pytest.approx(1.0)


def test_acceleration_is_clamped_from_the_previous_output():
    sup = _sup(qdd_max=(0.02, 0.02, 0.02, 1.0, 1.0))
    target = _along_axis(-1.5e-3)
    safe, stop = sup.check(_cmd(target), _ctx())
    assert stop is None and "acceleration" in safe.clamped
    assert np.all(np.abs(safe.qdot) <= np.array([0.02, 0.02, 0.02, 1.0, 1.0]) * DT + 1e-15)
    prev = safe.qdot
    safe2, _ = sup.check(_cmd(target, t=T + DT), _ctx(t=T + DT))
    assert np.all(np.abs(safe2.qdot - prev) <= np.array([0.02, 0.02, 0.02, 1.0, 1.0]) * DT + 1e-15)


def test_joint_limit_stops_motion_outward_only():
    q = Q0.copy()
    q[0] = 0.05 - 1e-7
    sup = _sup()
    out = np.array([1e-3, 0, 0, 0, 0])
    stop = sup.check(_cmd(out), _ctx(q=q, p_rcm=None))[1]
    assert stop.code is StopCode.JOINT_LIMIT and "joint 0" in stop.message
    assert sup.check(_cmd(-out), _ctx(q=q, p_rcm=None))[1] is None


def test_rcm_error_bound():
    sup = _sup(rcm_error_max_m=50e-6, qdd_max=(1.0,) * 5, tip_speed_max_m_s=1.0)
    lateral = np.array([1e-3, 0.0, 0.0, 0.0, 0.0])  # pure stage motion: levers the sclera
    ok, stop = sup.check(_cmd(lateral), _ctx())
    assert stop is None  # 20 µm in one cycle is inside the bound
    rcm_far = RCM + np.cross(D0, [0, 0, 1]) / np.linalg.norm(np.cross(D0, [0, 0, 1])) * 60e-6
    stop = sup.check(_cmd(np.zeros(5)), _ctx(p_rcm=rcm_far))[1]
    assert stop.code is StopCode.RCM_ERROR and "60" in stop.message
    # A command that reduces an existing excess is allowed (recovery).
    e = KIN.rcm_error_vector(Q0, rcm_far)
    toward = np.concatenate([e / np.linalg.norm(e) * 1e-3, [0.0, 0.0]])
    assert sup.check(_cmd(toward), _ctx(p_rcm=rcm_far))[1] is None


def test_deeper_motion_needs_a_fresh_bscan():
    sup = _sup(bscan_stale_s=0.5)
    deeper = _along_axis(0.2e-3)
    assert sup.check(_cmd(deeper), _ctx())[1].code is StopCode.STALE_BSCAN
    stale = _bscan(300e-6, received_t=T - 0.8)
    stop = sup.check(_cmd(deeper), _ctx(bscan=stale))[1]
    assert stop.code is StopCode.STALE_BSCAN and "800 ms" in stop.message
    assert sup.check(_cmd(deeper), _ctx(bscan=_bscan(300e-6)))[1] is None
    # Shallower motion does not rely on the B-scan.
    assert sup.check(_cmd(-deeper), _ctx(bscan=stale))[1] is None


def test_far_from_tissue_an_older_bscan_still_licenses_deeper_motion():
    """With the tip >= far_clearance_m above the ILM (carried forward by the kinematics), a B-scan up to
    far_stale_s old still bounds the depth; near tissue, or older, or without the motion since, it does not."""
    deeper = _along_axis(0.2e-3)
    for gap, age, ok in ((1.0e-3, 0.8, True), (1.0e-3, 1.6, False), (0.31e-3, 0.8, True), (0.29e-3, 0.8, False)):
        sup = _sup(bscan_stale_s=0.5, far_clearance_m=300e-6, far_stale_s=1.5)
        t0 = T - age
        old = _bscan(gap, received_t=t0)
        sup.check(_cmd(-deeper, t=t0), _ctx(t=t0, bscan=old))  # the pose at the B-scan's capture is known
        stop = sup.check(_cmd(deeper), _ctx(bscan=old))[1]
        assert (stop is None) is ok, (gap, age, stop)
        if not ok:
            assert stop.code is StopCode.STALE_BSCAN and f"{age * 1e3:.0f} ms" in stop.message
    # Not inserting, the ILM is the nearest tissue: without it (only the RPE), the strict limit.
    sup = _sup(bscan_stale_s=0.5, far_clearance_m=300e-6, far_stale_s=1.5)
    old = _bscan(1.0e-3, received_t=T - 0.8)
    no_ilm = type(old)(**{**old.__dict__, "ilm_row": np.full_like(old.ilm_row, np.nan)})
    assert no_ilm.tip_to_ilm_m() is None and no_ilm.tip_to_rpe_m() is not None
    sup.check(_cmd(-deeper, t=T - 0.8), _ctx(t=T - 0.8, bscan=no_ilm))
    assert sup.check(_cmd(deeper), _ctx(bscan=no_ilm))[1].code is StopCode.STALE_BSCAN
    # Without the pose at capture time the motion since is unknown: strict limit.
    sup = _sup(bscan_stale_s=0.5)
    assert sup.check(_cmd(deeper), _ctx(bscan=_bscan(1.0e-3, received_t=T - 0.8)))[1].code is StopCode.STALE_BSCAN


def test_a_bscan_that_lost_the_tip_falls_back_to_the_newest_that_showed_it_while_fresh():
    """Tracking can lag a fast lateral move: the newest B-scan misses the tip, the one before saw it."""
    sup = _sup(bscan_stale_s=0.5)
    deeper = _along_axis(0.2e-3)
    good = _bscan(300e-6, received_t=T - 0.2)
    assert sup.check(_cmd(-deeper), _ctx(bscan=good))[1] is None  # seen (any motion)
    lost = type(good)(**{**good.__dict__, "tip_px": None, "base_px": None, "received_t": T})
    assert sup.check(_cmd(deeper), _ctx(bscan=lost))[1] is None  # judged on the good one, 200 ms old
    later = T + 0.4  # the good one is now 600 ms old
    stop = sup.check(_cmd(deeper, t=later), _ctx(t=later, bscan=lost))[1]
    assert stop.code is StopCode.STALE_BSCAN and "600 ms" in stop.message
    fresh_sup = _sup(bscan_stale_s=0.5)  # never saw the tip: nothing to fall back to
    stop = fresh_sup.check(_cmd(deeper), _ctx(bscan=lost))[1]
    assert stop.code is StopCode.STALE_BSCAN and "without the tip" in stop.message
    # the depth margins still hold on the fallback: a tip 3 µm above the ILM may not go deeper
    near = _sup(bscan_stale_s=0.5)
    close = _bscan(3e-6, received_t=T - 0.1)
    near.check(_cmd(-deeper), _ctx(bscan=close))
    lost_close = type(close)(**{**close.__dict__, "tip_px": None, "base_px": None, "received_t": T})
    assert near.check(_cmd(deeper), _ctx(bscan=lost_close))[1].code is StopCode.DEPTH_ILM


def test_staleness_uses_the_receivers_clock():
    """A sender whose clock runs ahead reports a negative latency; the B-scan is still old."""
    sup = _sup(bscan_stale_s=0.5)
    skewed = _bscan(300e-6, received_t=T - 0.8, latency_s=-5.0)
    assert sup.check(_cmd(_along_axis(0.2e-3)), _ctx(bscan=skewed))[1].code is StopCode.STALE_BSCAN
    # A positive latency makes data older, never younger.
    late = _bscan(300e-6, received_t=T - 0.3, latency_s=0.3)
    assert sup.check(_cmd(_along_axis(0.2e-3)), _ctx(bscan=late))[1].code is StopCode.STALE_BSCAN


def test_depth_guard_ilm_while_not_inserting():
    sup = _sup(ilm_margin_m=5e-6)
    deeper = _along_axis(0.5e-3)
    stop = sup.check(_cmd(deeper), _ctx(bscan=_bscan(8e-6)))[1]
    assert stop.code is StopCode.DEPTH_ILM
    assert sup.check(_cmd(deeper), _ctx(bscan=_bscan(8e-6), allow_below_ilm=True))[1] is None


def test_depth_guard_rpe():
    sup = _sup(rpe_margin_m=10e-6)
    deeper = _along_axis(0.5e-3)
    # ILM 188 µm above the tip's depth: tip inside the retina, RPE 12 µm below it.
    b = _bscan(-188e-6)
    stop = sup.check(_cmd(deeper), _ctx(bscan=b, allow_below_ilm=True))[1]
    assert stop.code is StopCode.DEPTH_RPE
    assert sup.check(_cmd(-deeper), _ctx(bscan=b, allow_below_ilm=True))[1] is None  # backing out is fine


def test_depth_guard_subretinal_goal_margin():
    sup = _sup(goal_margin_m=30e-6)
    deeper = _along_axis(0.3e-3)
    b = _bscan(-100e-6)  # tip 100 µm inside the retina, RPE 100 µm further down
    goal_row = b.tip_px[1] - 40e-6 / b.geometry.depth_spacing_m  # goal 40 µm *above* the tip: passed by 40
    stop = sup.check(_cmd(deeper), _ctx(bscan=b, allow_below_ilm=True, subretinal_goal_row=goal_row))[1]
    assert stop.code is StopCode.DEPTH_GOAL
    goal_row_ok = b.tip_px[1] + 20e-6 / b.geometry.depth_spacing_m
    assert sup.check(_cmd(deeper), _ctx(bscan=b, allow_below_ilm=True, subretinal_goal_row=goal_row_ok))[1] is None


def test_depth_guard_accounts_for_motion_since_the_bscan():
    """The tip moved 40 µm deeper after the B-scan was captured: the guard uses its own pose history."""
    sup = _sup(ilm_margin_m=5e-6)
    q_then = Q0.copy()
    q_now = Q0 + 40e-6 * np.concatenate([[0, 0, -1.0], [0, 0]])
    b = _bscan(60e-6, received_t=T - 0.05, latency_s=0.05, q=q_then)  # captured at T - 0.1 (60 µm gap then)
    sup.check(_cmd(np.zeros(5), t=T - 0.1), _ctx(t=T - 0.1, q=q_then))
    deeper = _along_axis(0.3e-3, q_now)
    assert sup.check(_cmd(deeper), _ctx(q=q_now, bscan=b))[1] is None  # 20 µm left: still above the margin
    q_deeper = Q0 + 55e-6 * np.concatenate([[0, 0, -1.0], [0, 0]])
    stop = sup.check(_cmd(deeper, t=T + DT), _ctx(t=T + DT, q=q_deeper, bscan=b))[1]
    assert stop.code is StopCode.DEPTH_ILM


def test_microscope_staleness_while_servoing():
    sup = _sup(detection_stale_s=0.5)
    move = np.array([1e-4, 0.0, 0.0, 0.0, 0.0])
    old = MicroscopeDetection(T - 1.0, (300.0, 200.0), (250.0, 200.0), 0.9)
    fresh = MicroscopeDetection(T - 0.05, (300.0, 200.0), (250.0, 200.0), 0.9)
    assert sup.check(_cmd(move), _ctx(detection=old, requires_microscope=True))[1].code is StopCode.STALE_DETECTION
    assert sup.check(_cmd(move), _ctx(requires_microscope=True))[1].code is StopCode.STALE_DETECTION
    assert sup.check(_cmd(move), _ctx(detection=fresh, requires_microscope=True))[1] is None
    assert sup.check(_cmd(move), _ctx(detection=old, requires_microscope=False))[1] is None


def test_every_stop_has_a_code_and_a_message():
    sup = _sup()
    stop = sup.check(_cmd(_along_axis(0.2e-3)), _ctx())[1]
    assert isinstance(stop.code, StopCode) and len(stop.message) > 10 and stop.t == T
