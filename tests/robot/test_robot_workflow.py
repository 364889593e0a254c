"""The workflow state machine: transitions, goal validation, perception loss, and a closed-loop trial."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest

from eyesurg.sim.plant import KinematicPlant, PlanarRetina, SyntheticCamera
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.loop import AutonomyLoop
from services.robot.logic.retina_motion import RetinaMotion
from services.robot.logic.settings import InsertionSettings, PerceptionSettings, RobotSettings, WorkflowSettings
from services.robot.logic.types import (
    BScanGeometry,
    BScanPerception,
    MotionMode,
    OperatorCommand,
    RobotState,
    Stop,
    StopCode,
)
from services.robot.logic.types import CommandKind as K
from services.robot.logic.workflow import TaskState, Workflow

KIN = Kinematics()
Q0 = np.zeros(5)
P0 = KIN.tip(Q0)
GOAL_PX = (372.0, 205.0)


def cmd(kind, t, px=None, **kw):
    return OperatorCommand(kind, t, px, **kw)


class World:
    """Plant + synthetic camera and B-scan + the autonomy loop, stepped in lockstep."""

    def __init__(self, seed=0, settings=None):
        self.settings = settings or RobotSettings()
        self.dt = self.settings.mpc.dt
        self.loop = AutonomyLoop(self.settings, KIN)
        self.plant = KinematicPlant(Q0, self.dt, seed=seed)
        self.cam = SyntheticCamera(centre_m=P0[:2].copy())
        self.retina = PlanarRetina(z_ilm0=P0[2] - 0.6e-3, slope=np.array([0.02, -0.01]))
        self.retina.z_ilm0 -= self.retina.slope @ P0[:2]  # ILM 600 µm below the start
        self.rng = np.random.default_rng(seed)
        self.k = 0
        self.max_rcm = 0.0
        self.events = []
        self.stops = []

    def sense(self):
        t = self.plant.t
        det = self.cam.detect(self.plant.tip, t, 0.2, self.rng) if self.k % 2 == 0 else None
        b = (
            self.retina.perceive(self.plant.tip, KIN.needle_direction(self.plant.q), t, 0.3, self.rng)
            if self.k % 4 == 0
            else None
        )
        return det, b

    def step(self, commands=()):
        det, b = self.sense()
        out = self.loop.step(self.plant.t, self.plant.measure(), det, b, list(commands))
        self.plant.apply(out.command.qdot)
        self.k += 1
        self.events += list(out.workflow.events)
        if out.stop is not None:
            self.stops.append(out.stop)
        if out.workflow.p_rcm is not None:
            self.max_rcm = max(self.max_rcm, KIN.rcm_error(self.plant.q, out.workflow.p_rcm))
        return out

    def run_until(self, state, max_steps, commands_at=None):
        commands_at = commands_at or {}
        for i in range(max_steps):
            out = self.step(commands_at.get(i, ()))
            if out.workflow.state is state:
                return out
        raise AssertionError(
            f"did not reach {state} in {max_steps} steps; now {out.workflow.state}: {out.workflow.message}"
        )

    def navigate_to_hover(self):
        """Confirm the entry, click the microscope goal, start, and navigate until the B-scan goal is asked."""
        t = self.plant.t
        self.step([cmd(K.CONFIRM_ENTRY, t, shaft_offset_m=0.012)])
        self.step([cmd(K.MICROSCOPE_GOAL, self.plant.t, GOAL_PX)])
        self.step([cmd(K.START, self.plant.t)])
        return self.run_until(TaskState.WAIT_BSCAN_GOAL, 1500)

    def bscan_goal_on_axis(self, depth_below_ilm_m: float):
        """A goal pixel on the needle's axis in the current B-scan, this far below the ILM."""
        b = self.retina.perceive(self.plant.tip, KIN.needle_direction(self.plant.q), self.plant.t)
        tip, base = b.to_metric(b.tip_px), b.to_metric(b.base_px)
        ax = (tip - base) / np.linalg.norm(tip - base)
        g = b.geometry
        to_ilm = b.tip_to_ilm_m()
        s = (to_ilm + depth_below_ilm_m) / ax[1]
        gm = tip + s * ax
        return (gm[0] / g.aline_spacing_m, gm[1] / g.depth_spacing_m), s


def _lift_the_retina_onto_the_waiting_needle(w: World) -> dict:
    """Holding for the injection: the RPE comes up to 8 µm below the tip over 0.5 s, stays 1 s, goes back
    down over 0.5 s; what the needle did."""
    ins, core = w.loop.workflow.insertion, w.loop.workflow.core
    end, stops0, events0 = ins._end(), len(w.stops), len(w.events)
    lift = float(w.plant.tip[2] - (w.retina.z_ilm(w.plant.tip[:2]) - w.retina.thickness_m)) - 8e-6
    n, backed = 25, 0.0
    for k in range(n + 50):
        if k < n:
            w.retina.z_ilm0 += lift / n
        up = w.step().workflow
        backed = max(backed, float((end - w.plant.tip) @ ins.line_u))
    rec = {"up": up, "backoffs_up": core.recoveries.get("tissue_backoff", 0), "backed_m": backed}
    for k in range(n + 150):
        if k < n:
            w.retina.z_ilm0 -= lift / n
        back = w.step().workflow
    rec.update(back=back, backoffs_back=core.recoveries.get("tissue_backoff", 0))
    rec.update(from_end_m=float(np.linalg.norm(w.plant.tip - end)), stops=len(w.stops) - stops0)
    rec["volume_requests"] = sum(e.kind == "volume_request" for e in w.events[events0:])
    return rec


@pytest.fixture(scope="module")
def trial():
    """One autonomous trial; the magnification changes and the microscope moves mid-navigation."""
    w = World(seed=3)
    t = lambda: w.plant.t  # noqa: E731
    w.step([cmd(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, t(), GOAL_PX)])
    w.step([cmd(K.START, t())])
    for _ in range(60):
        w.step()
    w.cam.scale_px_per_m *= 1.4
    w.cam.offset_px = w.cam.offset_px + np.array([6.0, -4.0])
    n_events = len(w.events)
    J_zoom = w.loop.workflow.servo.jacobian.J.copy()
    nav = w.run_until(TaskState.WAIT_BSCAN_GOAL, 1500)
    rec = {
        "nav": nav,
        "tip_px_err": float(np.linalg.norm(w.cam.project(w.plant.tip) - GOAL_PX)),
        "hover": float(w.plant.tip[2] - w.retina.z_ilm(w.plant.tip[:2])),
        "max_rcm_nav": w.max_rcm,
        "wf_at_goal": copy.deepcopy(w.loop.workflow),
        "robot_at_goal": w.plant.measure(),
        "bscan_at_goal": w.retina.perceive(w.plant.tip, KIN.needle_direction(w.plant.q), w.plant.t),
        "world": w,
        "J_zoom": J_zoom,
        "jacobian_updates_after_zoom": sum(e.kind == "jacobian" for e in w.events[n_events:]),
    }
    goal_px, dist = w.bscan_goal_on_axis(100e-6)
    p_start, d_start = w.plant.tip.copy(), KIN.needle_direction(w.plant.q)
    out = w.step([cmd(K.BSCAN_GOAL, t(), goal_px)])
    rec["goal_reply"] = out.replies[0]
    rec["expected_distance"] = dist
    w.step([cmd(K.START, t())])
    inject = w.run_until(TaskState.INJECT, 400)
    rec["inject"] = inject
    rec["tip_inserted"] = w.plant.tip.copy()
    rec["p_start"], rec["d_start"] = p_start, d_start
    rec["depth_below_ilm"] = float(w.retina.z_ilm(w.plant.tip[:2]) - w.plant.tip[2])
    for _ in range(10):
        w.step()
    rec["inject_rise"] = _lift_the_retina_onto_the_waiting_needle(w)
    done = w.run_until(TaskState.DONE, 600, {0: [cmd(K.RETRACT, t())]})
    rec["done"] = done
    rec["max_rcm"] = w.max_rcm
    return rec


# ---- closed loop -----------------------------------------------------------------------------


def test_navigation_reaches_the_goal_pixel_30um_above_the_ilm(trial):
    assert trial["tip_px_err"] < 1.5  # true projection; the workflow saw <= 1 px on noisy detections
    assert trial["nav"].workflow.pixel_error_px <= 1.0
    assert abs(trial["hover"] - 30e-6) < 8e-6
    assert trial["max_rcm_nav"] < 5e-6


def test_jacobian_adapted_to_the_new_magnification(trial):
    """Broyden corrects the Jacobian along the directions moved: the image scale it implies grows."""
    assert trial["jacobian_updates_after_zoom"] >= 1
    J = trial["nav"].workflow.jacobian_px_per_m
    scale = lambda M: np.sqrt(abs(np.linalg.det(M)))  # noqa: E731
    assert scale(J) > 1.1 * scale(trial["J_zoom"])


def test_insertion_reaches_the_goal_along_the_axis(trial):
    assert trial["goal_reply"].accepted, trial["goal_reply"].message
    assert trial["inject"].workflow.insertion_distance_m == pytest.approx(trial["expected_distance"], abs=3e-6)
    moved = trial["tip_inserted"] - trial["p_start"]
    along = moved @ trial["d_start"]
    off_axis = np.linalg.norm(moved - along * trial["d_start"])
    assert along == pytest.approx(trial["expected_distance"], abs=5e-6)
    assert off_axis < 5e-6
    assert trial["depth_below_ilm"] == pytest.approx(100e-6, abs=10e-6)
    assert any(e.kind == "volume_request" for e in trial["world"].events)


def test_retract_finishes_the_trial(trial):
    done = trial["done"].workflow
    assert done.state is TaskState.DONE
    assert trial["world"].plant.tip[2] > trial["tip_inserted"][2] + 300e-6
    assert trial["max_rcm"] < 5e-6
    assert {"navigate", "insert", "retract"} <= set(done.durations_s)
    assert trial["world"].stops == []


# ---- goal validation (on a copy of the workflow at wait_bscan_goal) ---------------------------


def _at_goal(trial):
    wf = copy.deepcopy(trial["wf_at_goal"])
    robot = trial["robot_at_goal"]
    b = replace(trial["bscan_at_goal"], received_t=robot.t)
    wf.step(robot.t, robot, None, b)
    return wf, robot, b


def _goal_reply(wf, robot, px):
    out = wf.step(robot.t, robot, commands=[cmd(K.BSCAN_GOAL, robot.t, px)])
    return out.replies[0], out


def test_bscan_goal_rejections_change_nothing(trial):
    wf, robot, b = _at_goal(trial)
    col, row = b.tip_px
    ilm, rpe = b.ilm_at(col), b.rpe_at(col)
    cases = {
        "outside": (b.geometry.n_alines + 5.0, row),
        "above the ILM": (col, ilm - 3.0),
        "below the RPE": (col, rpe + 3.0),
        "too close to the RPE": (col, rpe - 4.0),  # 10.4 µm above it
        "off the needle axis": (col + 40.0, 0.5 * (ilm + rpe)),
    }
    for what, px in cases.items():
        reply, out = _goal_reply(wf, robot, px)
        assert not reply.accepted and what in reply.message, (what, reply.message)
        assert out.state is TaskState.WAIT_BSCAN_GOAL and out.bscan_goal_px is None
        assert out.insertion_distance_m is None
        assert any(e.kind == "rejected" for e in out.events)


def test_bscan_goal_behind_the_tip_is_rejected(trial):
    wf, robot, b = _at_goal(trial)
    inside = replace(b, ilm_row=b.ilm_row - 60.0)  # the tip 126 µm inside the retina
    wf.step(robot.t, robot, None, inside)
    tip, base = b.to_metric(b.tip_px), b.to_metric(b.base_px)
    ax = (tip - base) / np.linalg.norm(tip - base)
    back = tip - 20e-6 * ax
    reply, _ = _goal_reply(wf, robot, (back[0] / 5.3e-6, back[1] / 2.6e-6))
    assert not reply.accepted and "behind the needle tip" in reply.message


def test_bscan_goal_needs_layers_at_its_column(trial):
    wf, robot, b = _at_goal(trial)
    valid = b.layer_valid.copy()
    valid[:] = False
    wf.step(robot.t, robot, None, replace(b, layer_valid=valid))
    reply, _ = _goal_reply(wf, robot, (b.tip_px[0] + 5, b.tip_px[1] + 20))
    assert not reply.accepted and "segmentation" in reply.message


def test_bscan_goal_distance_uses_anisotropic_spacing(trial):
    wf, robot, b = _at_goal(trial)
    tip, base = b.to_metric(b.tip_px), b.to_metric(b.base_px)
    ax = (tip - base) / np.linalg.norm(tip - base)
    g = b.tip_to_ilm_m() + 60e-6
    gm = tip + (g / ax[1]) * ax
    px = (gm[0] / b.geometry.aline_spacing_m, gm[1] / b.geometry.depth_spacing_m)
    reply, out = _goal_reply(wf, robot, px)
    assert reply.accepted, reply.message
    dcol, drow = px[0] - b.tip_px[0], px[1] - b.tip_px[1]
    expected = np.hypot(dcol * 5.3e-6, drow * 2.6e-6)
    assert out.insertion_distance_m == pytest.approx(expected, rel=1e-9)
    assert out.waiting_for == "operator: start insertion"


def test_insert_pause_resume_abort_retract(trial):
    wf, robot, b = _at_goal(trial)
    tip, base = b.to_metric(b.tip_px), b.to_metric(b.base_px)
    ax = (tip - base) / np.linalg.norm(tip - base)
    gm = tip + ((b.tip_to_ilm_m() + 60e-6) / ax[1]) * ax
    _goal_reply(wf, robot, (gm[0] / 5.3e-6, gm[1] / 2.6e-6))
    t = robot.t
    out = wf.step(t, robot, None, b, [cmd(K.START, t)])
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.INSERT
    assert out.allow_below_ilm
    out = wf.step(t, robot, None, b, [cmd(K.PAUSE, t)])
    assert out.state is TaskState.PAUSED and out.target.mode is MotionMode.HOLD
    assert "resume" in out.waiting_for
    out = wf.step(t, robot, None, b, [cmd(K.RESUME, t)])
    assert out.state is TaskState.INSERT
    out = wf.step(t, robot, None, b, [cmd(K.ABORT, t)])
    assert out.state is TaskState.ABORTED
    out = wf.step(t, robot, None, b, [cmd(K.NEW_TRIAL, t)])
    assert not out.replies[0].accepted and "retract first" in out.replies[0].message
    out = wf.step(t, robot, None, b, [cmd(K.RETRACT, t)])
    assert out.state is TaskState.RETRACT and out.target.mode is MotionMode.RETRACT


def _inserting(trial):
    """The workflow inserting towards a goal on the needle axis 60 µm below the ILM."""
    wf, robot, b = _at_goal(trial)
    tip, base = b.to_metric(b.tip_px), b.to_metric(b.base_px)
    ax = (tip - base) / np.linalg.norm(tip - base)
    gm = tip + ((b.tip_to_ilm_m() + 60e-6) / ax[1]) * ax
    _goal_reply(wf, robot, (gm[0] / 5.3e-6, gm[1] / 2.6e-6))
    wf.step(robot.t, robot, None, b, [cmd(K.START, robot.t)])
    return wf, robot, b


def test_bscan_loss_during_insertion_pauses(trial):
    wf, robot, b = _inserting(trial)
    # One B-scan in which the net missed the needle is not a reason to stop (the supervisor judges
    # each deeper step); nothing trusted for insert_stale_s is.
    grace = wf.s.perception.insert_stale_s
    t0 = robot.t
    lost = replace(b, tip_px=None, received_t=t0 + 0.02)
    out = wf.step(t0 + 0.02, replace(robot, t=t0 + 0.02), None, lost)
    assert out.state is TaskState.INSERT
    t = t0 + grace + 0.02
    out = wf.step(t, replace(robot, t=t), None, replace(lost, received_t=t))
    assert out.state is TaskState.PAUSED and "not detected in the B-scan" in out.message
    out = wf.step(t + 0.02, replace(robot, t=t + 0.02), commands=[cmd(K.RESUME, t + 0.02)])
    assert out.state is TaskState.PAUSED and not out.replies[0].accepted


def test_insertion_holds_while_breathing_lifts_the_retina_to_the_tip(trial):
    """The retina rises to within rpe_hold_m of the tip: the insertion holds still (the supervisor would stop
    the next deeper step) and goes on once it is rpe_hold_hysteresis_m further away; held rpe_hold_max_s
    it pauses for the operator."""
    wf, robot, b = _inserting(trial)
    wf.trust.retina.min_samples = 10**6  # the carried-forward clearance alone (the prediction: tests below)
    ins = wf.s.insertion
    t = robot.t

    def seen(to_rpe_m, at):
        rows = b.rpe_row - (b.tip_to_rpe_m() - to_rpe_m) / b.geometry.depth_spacing_m
        return replace(b, rpe_row=rows, received_t=at)

    def step(to_rpe_m):
        nonlocal t
        t = round(t + 0.04, 6)
        return wf.step(t, replace(robot, t=t), None, seen(to_rpe_m, t))

    out = step(40e-6)
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.INSERT
    out = step(ins.rpe_hold_m - 1e-6)  # in the hold band, above the back-off one
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.HOLD
    assert "above the RPE (the retina came up)" in out.message
    out = step(ins.rpe_hold_m + ins.rpe_hold_hysteresis_m - 1e-6)  # within the hysteresis: still holding
    assert out.target.mode is MotionMode.HOLD
    out = step(ins.rpe_hold_m + ins.rpe_hold_hysteresis_m + 1e-6)
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.INSERT
    waits = wf.waits
    out = step(ins.rpe_hold_m - 1.5e-6)
    assert out.target.mode is MotionMode.HOLD and wf.waits == waits + 1
    t_hold = t
    while t - t_hold <= ins.rpe_hold_max_s:
        out = step(ins.rpe_hold_m - 1.5e-6)
        if out.state is TaskState.PAUSED:
            break
        assert out.target.mode is MotionMode.HOLD
    assert out.state is TaskState.PAUSED and "above the RPE" in out.message
    assert ins.rpe_hold_max_s < t - t_hold <= ins.rpe_hold_max_s + 0.1
    assert wf.waits == waits + 1  # one hold, not one per cycle


def _rising(trial, to_rpe_um):
    """Feed the inserting workflow B-scans (every 40 ms) whose RPE lies ``to_rpe_um`` below the still tip."""
    wf, robot, b = _inserting(trial)
    wf.trust.retina.reset()
    t, outs = robot.t, []
    for v in to_rpe_um:
        t = round(t + 0.04, 6)
        rows = b.rpe_row - (b.tip_to_rpe_m() - v * 1e-6) / b.geometry.depth_spacing_m
        seen = replace(b, rpe_row=rows, received_t=t, latency_s=0.0)
        outs.append(wf.step(t, replace(robot, t=t), None, seen))
    if outs:  # the newest B-scan arrives 60 ms after its capture, as live
        late = replace(seen, received_t=t + 0.06, latency_s=0.06)
        outs.append(wf.step(t + 0.06, replace(robot, t=t + 0.06), None, late))
    return wf, outs


def test_a_rising_retina_is_judged_where_it_is_predicted_now(trial):
    """The retina rises 2 µm per B-scan: the clearance counts the rise over the B-scan's latency too."""
    wf, outs = _rising(trial, [30.0, 28.0, 26.0, 24.0, 22.0])
    now = wf.trust.rpe_clearance_now()
    b = wf.trust.bscan
    carried = wf.trust.carried_forward(b, b.tip_to_rpe_m())
    assert now is not None and carried is not None and now < carried
    assert wf.trust.retina.velocity() == pytest.approx(50e-6, rel=0.05)  # 2 µm per 40 ms


def test_the_dimple_springing_back_under_the_tip_is_not_the_retina_rising(trial):
    """Past the puncture the RPE under the tip springs back up (the needle's dimple relaxes) while the retina
    ahead of the tip stays put: the clearance is the latest B-scan's, carried forward, with no rise on top."""
    wf, robot, b = _inserting(trial)
    wf.trust.retina.reset()
    cols = np.arange(b.geometry.n_alines)
    near = np.abs(cols - b.tip_px[0]) * b.geometry.aline_spacing_m < 0.3e-3
    t = robot.t
    for v in [30.0, 28.0, 24.0, 20.0, 18.0]:  # under the tip only
        t = round(t + 0.04, 6)
        rows = b.rpe_row.copy()
        rows[near] -= (b.tip_to_rpe_m() - v * 1e-6) / b.geometry.depth_spacing_m
        wf.step(t, replace(robot, t=t), None, replace(b, rpe_row=rows, received_t=t, latency_s=0.0))
    late = replace(wf.trust.bscan, received_t=t + 0.06, latency_s=0.06)
    wf.step(t + 0.06, replace(robot, t=t + 0.06), None, late)
    carried = wf.trust.carried_forward(wf.trust.bscan, wf.trust.bscan.tip_to_rpe_m())
    assert wf.trust.retina.velocity() == pytest.approx(0.0, abs=1e-6)
    assert wf.trust.rpe_clearance_now() == pytest.approx(carried)


def test_the_retina_is_measured_ahead_of_the_tip_away_from_the_shaft(trial):
    """The reference RPE lies beyond the dimple on the side away from the needle's base; a B-scan whose
    stretch there is unsegmented gives no reference."""
    _, _, b = _inserting(trial)
    rm = RetinaMotion()
    ref = rm.reference(b)
    assert ref is not None
    dz = b.geometry.depth_spacing_m
    cols = np.arange(b.geometry.n_alines)
    ahead = (cols - b.tip_px[0]) * np.sign(b.tip_px[0] - b.base_px[0])
    behind_rows = np.where(ahead < 0, b.rpe_row - 40.0, b.rpe_row)  # the shaft's side: ignored
    assert rm.reference(replace(b, rpe_row=behind_rows)) == pytest.approx(ref)
    up = np.where(ahead > 0, b.rpe_row - 4.0, b.rpe_row)  # 4 rows higher ahead of the tip
    assert rm.reference(replace(b, rpe_row=up)) == pytest.approx((ref[0] + 4 * dz, ref[1]))
    unsegmented = b.layer_valid & (ahead <= 0)
    assert rm.reference(replace(b, layer_valid=unsegmented)) is None


def test_a_sloped_retina_sliding_under_a_moving_needle_is_not_its_own_motion():
    """The tip advances 100 µm per B-scan over an RPE rising 0.2 µm per µm ahead: the reference stretch rises
    with it, yet the retina itself stands still; the rise under the tip is the slope times the tip's move."""
    g = BScanGeometry(5.3e-6, 2.6e-6, 512, 1024)
    cols = np.arange(g.n_alines)
    rm = RetinaMotion()
    for i in range(6):
        along = 100e-6 * i
        lateral = along + (cols - 256.0) * g.aline_spacing_m
        rpe = 800.0 - 0.2 * lateral / g.depth_spacing_m
        b = BScanPerception(0.04 * i, (256.0, 600.0), (156.0, 560.0), 0.9, rpe - 80.0, rpe, np.ones(512, bool), g)
        rm.observe(b, along)
    assert rm.velocity() == pytest.approx(0.0, abs=1e-9)
    assert rm.rise(0.2, 0.3, moved_along_m=50e-6) == pytest.approx(10e-6, rel=1e-6)
    assert rm.rise(0.2, 0.3) == pytest.approx(0.0, abs=1e-12)


def test_tissue_rising_onto_the_needle_makes_it_back_off_along_its_axis(trial):
    ins = InsertionSettings()
    wf, outs = _rising(trial, [30.0, 24.0, 18.0, 13.0, 10.0])
    last = outs[-1]
    assert last.state is TaskState.INSERT and last.target.mode is MotionMode.INSERT
    assert "backing off" in last.message and wf.core.recoveries.get("tissue_backoff") == 1
    progress = float((wf.core.p - wf.insertion.line_o) @ wf.insertion.line_u)
    assert wf.insertion.backoff_to < progress  # the target lies behind the tip on the insertion line
    assert any(e.kind == "backoff" for o in outs for e in o.events)
    # Once the retina went back down, the insertion goes on towards the goal.
    wf2, outs2 = _rising(trial, [30.0, 24.0, 18.0, 13.0, 10.0, 20.0, 30.0, 40.0, 40.0, 40.0])
    assert wf2.insertion.backoff_to is None and outs2[-1].target.mode is MotionMode.INSERT
    assert outs2[-1].target.position is not None
    assert ins.rpe_backoff_m < ins.rpe_hold_m


def test_a_back_off_only_goes_back_and_never_plans_deeper_than_the_tip(trial):
    """The back-off runs on B-scans of any age, and near the RPE the supervisor stops any deeper motion on one
    over 0.5 s old: a tip that overshot the back-off point stays where it is, and no plan goes deeper than it."""
    wf, _ = _rising(trial, [30.0, 24.0, 18.0, 13.0, 10.0])
    ins = wf.insertion
    o, u, back_to = ins.line_o, ins.line_u, ins.backoff_to
    for progress in (back_to + 20e-6, back_to - 15e-6):  # still on the way back; overshot past the point
        wf.core.p = o + progress * u
        target = ins.insert_target()
        dist = float((target.position - o) @ u)
        assert dist == pytest.approx(min(back_to, progress), abs=1e-12)
        assert target.depth_limit is not None and target.depth_limit.violation(wf.core.p) == pytest.approx(
            0.0, abs=1e-12
        )
        assert target.depth_limit.violation(wf.core.p + 1e-6 * u) > 0.0  # deeper along the axis is out


def test_tissue_rising_onto_the_needle_held_for_the_injection_backs_it_off_then_back_to_the_goal(trial):
    """Breathing lifts the retina onto the needle waiting for the injection: it backs off along its axis,
    and once the retina went back down it returns to the insertion's end point and holds there."""
    r = trial["inject_rise"]
    assert r["up"].state is TaskState.INJECT and r["backoffs_up"] == 1
    assert r["backed_m"] > 10e-6  # behind the end point along the axis
    assert r["back"].state is TaskState.INJECT and r["backoffs_back"] == 1
    assert r["from_end_m"] < 5e-6
    assert r["back"].target.mode is MotionMode.HOLD and "back at the subretinal goal" in r["back"].message
    assert r["stops"] == 0
    assert r["volume_requests"] == 1  # the injection site scanned again, the needle back at the goal


def test_settings_refuse_a_backoff_band_outside_the_supervisors_margin():
    with pytest.raises(ValueError, match="rpe_backoff_m"):
        RobotSettings(workflow=WorkflowSettings(insertion=InsertionSettings(rpe_backoff_m=9e-6)))


def test_settings_refuse_an_rpe_hold_inside_the_supervisors_margin():
    with pytest.raises(ValueError, match="rpe_hold_m"):
        RobotSettings(workflow=WorkflowSettings(insertion=InsertionSettings(rpe_hold_m=10e-6)))


def test_insertion_rides_out_pipeline_latency_but_not_stale_bscans(trial):
    """A live pipeline delivers trusted B-scans ~300 ms after capture at 8 Hz: insertion goes on (the
    0.5 s staleness limit bounds latency; insert_stale_s bounds only a run of missed B-scans); a trusted
    B-scan older than hold_late_s (0.4 s) holds the needle still until a fresh one comes, and one older
    than late_pause_s (1.5 s) pauses it."""
    wf, robot, b = _inserting(trial)
    t = robot.t
    for _ in range(8):
        t += 0.125
        late = replace(b, received_t=t, latency_s=0.3)
        out = wf.step(t, replace(robot, t=t), None, late)
        assert out.state is TaskState.INSERT and out.target.mode is MotionMode.INSERT, out.message
    t += 0.25  # nothing new: the last one is now 0.55 s old
    out = wf.step(t, replace(robot, t=t), None, None)
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.HOLD
    assert "holding for a fresh B-scan perception (the last is 550 ms old)" in out.message
    assert not out.requires_microscope and wf.waits == 1
    t += 0.05
    out = wf.step(t, replace(robot, t=t), None, replace(b, received_t=t, latency_s=0.3))  # a fresh one
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.INSERT
    t += wf.s.perception.late_pause_s - 0.3 + 0.05  # then nothing for 1.55 s since its capture
    out = wf.step(t, replace(robot, t=t), None, None)
    assert out.state is TaskState.PAUSED and "B-scan perception is 1550 ms old" in out.message
    assert wf.waits == 1  # still one hold: the pause ended it, it did not start another


def _unsegmented_at_the_tip(b: BScanPerception) -> BScanPerception:
    """The same B-scan with no layers segmented within reach of the tip's column (as under a shadow)."""
    valid = np.asarray(b.layer_valid, bool).copy()
    c = int(round(b.tip_px[0]))
    valid[max(0, c - b.LAYER_REACH_COLS - 2) : c + b.LAYER_REACH_COLS + 3] = False
    return replace(b, layer_valid=valid)


def test_insertion_is_timed_on_the_bscan_that_shows_the_rpe_under_the_tip(trial):
    """Trusted B-scans whose layers are unsegmented around the tip license no deeper step (the supervisor's
    depth guard judges by the newest B-scan with the RPE under the tip): the insertion holds once that one is
    hold_late_s old, goes on when the RPE shows again, and pauses (never a supervisor stop) once it is
    late_pause_s old."""
    wf, robot, b = _inserting(trial)
    t, ps = robot.t, wf.s.perception
    out = wf.step(t, replace(robot, t=t), None, replace(b, received_t=t))
    assert out.target.mode is MotionMode.INSERT
    seen = t
    for _ in range(3):  # 0.45 s of trusted B-scans without the RPE under the tip
        t += 0.15
        out = wf.step(t, replace(robot, t=t), None, _unsegmented_at_the_tip(replace(b, received_t=t)))
    assert t - seen > ps.hold_late_s
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.HOLD
    assert "shows the RPE under the needle tip (the last is 450 ms old)" in out.message
    t += 0.05
    out = wf.step(t, replace(robot, t=t), None, replace(b, received_t=t))  # the RPE again
    assert out.state is TaskState.INSERT and out.target.mode is MotionMode.INSERT, out.message
    seen = t
    while t - seen <= ps.late_pause_s:
        t += 0.15
        out = wf.step(t, replace(robot, t=t), None, _unsegmented_at_the_tip(replace(b, received_t=t)))
        if ps.hold_late_s < t - seen <= ps.late_pause_s:
            assert out.state is TaskState.INSERT and out.target.mode is MotionMode.HOLD, out.message
    assert out.state is TaskState.PAUSED and "no RPE segmentation under the needle tip" in out.message


def test_the_plant_insertion_never_meets_the_depth_guard_on_bscans_without_the_rpe():
    """Closed loop: during the insertion the B-scans lose the layers around the tip for 0.8 s; the needle
    stands still (no supervisor stop), then reaches the goal."""
    w = World(seed=5)
    t = lambda: w.plant.t  # noqa: E731
    w.navigate_to_hover()
    goal_px, _ = w.bscan_goal_on_axis(100e-6)
    w.step([cmd(K.BSCAN_GOAL, t(), goal_px)])
    w.step([cmd(K.START, t())])
    for _ in range(15):
        w.step()
    sense, k_end = w.sense, w.k + 40

    def shadowed():
        det, b = sense()
        return det, (_unsegmented_at_the_tip(b) if b is not None and w.k < k_end else b)

    w.sense = shadowed
    held, stops0 = False, len(w.stops)
    while w.k < k_end:
        out = w.step()
        held = held or "RPE under the needle tip" in out.workflow.message
        assert out.workflow.state is TaskState.INSERT, out.workflow.message
    assert held and len(w.stops) == stops0
    w.run_until(TaskState.INJECT, 400)
    assert len(w.stops) == stops0


class SlowBScans(World):
    """B-scans every 0.3 s that arrive 0.3 s after capture (a 2-core live pipeline): ages 0.3-0.6 s."""

    def __init__(self, seed=0):
        super().__init__(seed)
        self.captured = []

    def sense(self):
        t = self.plant.t
        det = self.cam.detect(self.plant.tip, t, 0.2, self.rng) if self.k % 2 == 0 else None
        self.captured.append((t, self.plant.tip.copy(), KIN.needle_direction(self.plant.q)))
        b = None
        if self.k % 15 == 0:
            tc, p, d = self.captured[max(0, len(self.captured) - 16)]
            b = replace(self.retina.perceive(p, d, t, 0.3, self.rng), latency_s=t - tc)
        return det, b


def test_navigation_holds_for_late_bscans_instead_of_being_stopped():
    """Near the retina the supervisor stops any deeper step on a B-scan over 0.5 s old; the workflow holds
    still from 0.4 s until a fresh one comes, so a slow pipeline costs time, not a stop and a pause."""
    w = SlowBScans(seed=3)
    t = lambda: w.plant.t  # noqa: E731
    w.step([cmd(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, t(), GOAL_PX)])
    w.step([cmd(K.START, t())])
    holding = 0
    for _ in range(1500):
        out = w.step()
        holding += out.workflow.target.mode is MotionMode.HOLD and out.workflow.state is TaskState.NAVIGATE
        assert out.workflow.state is not TaskState.PAUSED, out.workflow.message
        if out.workflow.state is TaskState.WAIT_BSCAN_GOAL:
            break
    assert out.workflow.state is TaskState.WAIT_BSCAN_GOAL
    assert not w.stops and w.loop.workflow.waits > 5 and holding > 50


class LostWhileAligning(World):
    """The B-scan loses the needle 0.2 s into the alignment, for good; the ILM is 200 µm below the tip."""

    def __init__(self, seed=0, settings=None):
        super().__init__(seed, settings)
        self.retina.z_ilm0 += 0.4e-3
        self.lost_from = None

    def sense(self):
        det, b = super().sense()
        if b is not None and self.lost_from is not None and self.plant.t >= self.lost_from:
            b = replace(b, tip_px=None, base_px=None, confidence=0.0)
        return det, b


def test_aligning_holds_then_pauses_when_the_bscan_loses_the_needle():
    """Aligning moves are not all level, so near the retina the supervisor would stop the first deeper one
    on a B-scan over 0.5 s old.  The workflow holds still from hold_late_s and pauses itself at late_pause_s;
    it never moves on in between (it used to, from 0.5 s, into a supervisor stop).  With no recovery left
    (before that, the pause is a back-off to look again)."""
    w = LostWhileAligning(seed=4, settings=replace(RobotSettings(), workflow=NO_RECOVERY))
    t = lambda: w.plant.t  # noqa: E731
    w.step([cmd(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, t(), GOAL_PX)])
    out = w.step([cmd(K.START, t())])
    w.lost_from = t() + 0.2
    held_from, paused_at = None, None
    for _ in range(200):
        out = w.step()
        wf = out.workflow
        if wf.state is TaskState.PAUSED:
            paused_at = t()
            break
        assert wf.state is TaskState.NAVIGATE and w.loop.workflow.phase.value == "align", wf.message
        if wf.target.mode is MotionMode.HOLD and held_from is None:
            held_from = t()
        if held_from is not None:
            assert wf.target.mode is MotionMode.HOLD, f"moved on at {t() - w.lost_from:.2f} s: {wf.message}"
    ps = w.settings.workflow.perception
    assert held_from is not None and paused_at is not None, out.workflow.message
    assert "needle not detected in the B-scan" in out.workflow.message
    assert ps.hold_late_s - 0.1 < held_from - w.lost_from <= ps.hold_late_s + 0.1
    assert ps.late_pause_s - 0.15 < paused_at - w.lost_from <= ps.late_pause_s + 0.1
    assert not w.stops


def test_lowering_re_aims_when_the_retina_comes_up_under_the_waypoint():
    """Eye motion lifts the retina 40 µm while the needle is lowered onto its last waypoint: the depth floor
    from the new B-scans stops the tip above that waypoint, so the workflow re-aims at the new hover
    height instead of waiting forever to arrive (a campaign trial timed out that way)."""
    w = World(seed=3)
    t = lambda: w.plant.t  # noqa: E731
    w.step([cmd(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, t(), GOAL_PX)])
    w.step([cmd(K.START, t())])
    hover = w.settings.workflow.navigation.hover_m
    for _ in range(3000):
        w.step()
        if w.plant.tip[2] - w.retina.z_ilm(w.plant.tip[:2]) < hover + 20e-6:
            break
    wp_before = w.loop.workflow.nav.wp.copy()
    w.retina.z_ilm0 += 40e-6
    out = w.run_until(TaskState.WAIT_BSCAN_GOAL, 1500)
    gap = float(w.plant.tip[2] - w.retina.z_ilm(w.plant.tip[:2]))
    assert abs(gap - hover) < 10e-6, gap
    assert out.workflow.state is TaskState.WAIT_BSCAN_GOAL and wp_before[2] < w.plant.tip[2]


def test_supervisor_stop_pauses_the_motion(trial):
    wf, robot, b = _at_goal(trial)
    wf.handle(cmd(K.RETRACT, robot.t))
    assert wf.state is TaskState.RETRACT
    wf.notify_stop(Stop(StopCode.RCM_ERROR, "RCM error 60 µm would exceed the 50 µm bound", robot.t))
    out = wf.output()
    assert out.state is TaskState.PAUSED and "RCM_ERROR" in out.message
    assert any(e.kind == "paused" for e in out.events)


# ---- transitions without motion --------------------------------------------------------------


def _robot(t):
    return RobotState(t, Q0.copy())


def _det(t, conf=0.9, tip=(320.0, 240.0)):
    from services.robot.logic.types import MicroscopeDetection

    return MicroscopeDetection(t, tip, None if tip is None else (tip[0] - 50, tip[1]), conf)


def _far_bscan(t, gap_m=1.0e-3):
    """A B-scan showing the needle at Q0 this far above a level retina."""
    return PlanarRetina(z_ilm0=P0[2] - gap_m, slope=np.zeros(2)).perceive(P0, KIN.needle_direction(Q0), t)


def test_navigation_without_any_bscan_stands_still_then_pauses():
    """Started with no B-scan that ever showed the needle (the plane still searching for it), aligning
    stands still rather than meet the supervisor's depth guard, and pauses once late_pause_s passed."""
    wf = _navigating()
    t, ps = 0.02, wf.s.perception
    while t + 0.04 <= 0.02 + ps.late_pause_s:
        t = round(t + 0.04, 6)
        out = wf.step(t, _robot(t), _det(t, tip=(300.0, 250.0)))
        assert out.state is TaskState.NAVIGATE and out.target.mode is MotionMode.HOLD, out.message
    t = round(t + 0.04, 6)
    out = wf.step(t, _robot(t), _det(t, tip=(300.0, 250.0)))
    assert out.state is TaskState.PAUSED and "no B-scan perception received" in out.message


def test_entry_goal_and_start_transitions():
    wf = Workflow()
    out = wf.step(0.0, _robot(0.0))
    assert out.state is TaskState.WAIT_ENTRY and "confirm entry" in out.waiting_for
    out = wf.step(0.02, _robot(0.02), commands=[cmd(K.MICROSCOPE_GOAL, 0.02, (100.0, 100.0))])
    assert not out.replies[0].accepted and out.microscope_goal_px is None
    out = wf.step(0.04, _robot(0.04), commands=[cmd(K.CONFIRM_ENTRY, 0.04, shaft_offset_m=0.01)])
    assert out.state is TaskState.WAIT_MICROSCOPE_GOAL
    np.testing.assert_allclose(out.p_rcm, P0 - 0.01 * KIN.needle_direction(Q0))
    assert not wf.handle(cmd(K.CONFIRM_ENTRY, 0.05)).accepted
    for px in [(-1.0, 10.0), (640.0, 10.0), (10.0, 480.0), (np.nan, 3.0)]:
        reply = wf.handle(cmd(K.MICROSCOPE_GOAL, 0.05, px))
        assert not reply.accepted and wf.goal_px is None
    assert "outside the 640x480 image" in wf.handle(cmd(K.MICROSCOPE_GOAL, 0.05, (700.0, 1.0))).message
    assert not wf.handle(cmd(K.START, 0.05)).accepted  # no goal yet
    assert wf.handle(cmd(K.MICROSCOPE_GOAL, 0.05, (400.0, 300.0))).accepted
    reply = wf.handle(cmd(K.START, 0.05))
    assert not reply.accepted and "no microscope detection" in reply.message
    out = wf.step(0.06, _robot(0.06), _det(0.06), commands=[cmd(K.START, 0.06)])
    # No B-scan has shown the needle yet: it stands still (the supervisor would stop a deeper step) ...
    assert out.state is TaskState.NAVIGATE and out.target.mode is MotionMode.HOLD
    assert "holding for a B-scan that shows the needle" in out.message
    out = wf.step(0.08, _robot(0.08), _det(0.08), _far_bscan(0.08))  # ... until one does
    assert out.state is TaskState.NAVIGATE and out.requires_microscope and out.target.mode is MotionMode.MOVE
    assert not wf.handle(cmd(K.BSCAN_GOAL, 0.06, (10.0, 10.0))).accepted  # wrong state


NO_RECOVERY = WorkflowSettings(navigation=replace(WorkflowSettings().navigation, max_recoveries=0))


def _navigating(t0=0.0, settings=None):
    wf = Workflow(settings)
    wf.step(t0, _robot(t0), commands=[cmd(K.CONFIRM_ENTRY, t0)])
    wf.step(
        t0 + 0.02,
        _robot(t0 + 0.02),
        _det(t0 + 0.02),
        commands=[cmd(K.MICROSCOPE_GOAL, t0 + 0.02, (400.0, 300.0)), cmd(K.START, t0 + 0.02)],
    )
    assert wf.state is TaskState.NAVIGATE
    return wf


def test_xy_alignment_puts_a_floor_just_below_the_waypoint():
    """Lateral moves pivot the needle about the RCM; the MPC gets a depth limit so they never lower the tip."""
    wf = _navigating()
    out = wf.step(0.04, _robot(0.04), _det(0.04, tip=(300.0, 250.0)), _far_bscan(0.04, gap_m=3e-3))
    lim = out.target.depth_limit
    assert out.target.mode is MotionMode.MOVE and lim is not None
    floor = -lim.offset  # normal -Z: z >= floor
    np.testing.assert_allclose(lim.normal, [0.0, 0.0, -1.0])
    assert floor == pytest.approx(out.target.position[2] - wf.s.navigation.align_floor_m)
    assert lim.violation(out.target.position) < 0 < lim.violation(out.target.position - [0, 0, 2e-6])


def test_low_confidence_pauses_navigation_and_resume_needs_good_perception():
    """One untrusted frame among good ones is no new information, not a reason to stop; nothing trusted
    for longer than the staleness limit (0.5 s) pauses (once the back-offs to look again are used up: none
    here), and resuming needs a trusted detection now."""
    wf = _navigating(settings=NO_RECOVERY)
    out = wf.step(0.04, _robot(0.04), _det(0.04, conf=0.2))
    assert out.state is TaskState.NAVIGATE  # the trusted detection of t=0.02 is still fresh
    t = 0.04
    while t < 0.5:
        t += 0.04
        out = wf.step(t, _robot(t), _det(t, conf=0.2))
    assert out.state is TaskState.NAVIGATE
    out = wf.step(0.6, _robot(0.6), _det(0.6, conf=0.2))
    assert out.state is TaskState.PAUSED and "confidence 0.20" in out.message and "nothing trusted" in out.message
    assert out.target.mode is MotionMode.HOLD
    reply = wf.handle(cmd(K.RESUME, 0.61))
    assert not reply.accepted and "cannot resume" in reply.message
    out = wf.step(0.62, _robot(0.62), _det(0.62), commands=[cmd(K.RESUME, 0.62)])
    assert out.replies[0].accepted and out.state is TaskState.NAVIGATE
    out = wf.step(0.64, _robot(0.64), _det(0.64, conf=0.2))
    wf.core.pause("test")
    reply = wf.handle(cmd(K.RESUME, 0.65))  # the newest detection is untrusted: no resume on it
    assert not reply.accepted and "confidence 0.20" in reply.message


def test_lost_needle_and_stale_detections_pause_navigation():
    """With the back-offs to look again used up (none here), a lost needle pauses."""
    wf = _navigating(settings=NO_RECOVERY)
    out = wf.step(0.04, _robot(0.04), _det(0.04, tip=None))
    assert out.state is TaskState.NAVIGATE  # one frame without the needle: the last trusted one is fresh
    out = wf.step(0.6, _robot(0.6), _det(0.6, tip=None))
    assert out.state is TaskState.PAUSED and "not detected" in out.message
    wf = _navigating(settings=NO_RECOVERY)
    out = wf.step(0.3, _robot(0.3))
    assert out.state is TaskState.NAVIGATE
    out = wf.step(0.6, _robot(0.6))  # last detection at 0.02: 580 ms old, nothing newer - a slow pipeline
    assert out.state is TaskState.NAVIGATE and out.target.mode is MotionMode.HOLD
    out = wf.step(1.6, _robot(1.6))  # 1580 ms old
    assert out.state is TaskState.PAUSED and "ms old" in out.message


def test_bscans_that_keep_missing_the_needle_make_it_back_off_and_look_again_before_a_pause():
    """The B-scans at the microscope's tip keep missing the needle: the plane is off, or the microscope's tip is a
    spot that is no needle, which only the robot's motion tells.  Before asking the operator the needle backs off
    and looks again (only a detection captured once that motion ended resumes the alignment); with the B-scans
    lost for good it pauses once the recoveries are spent, never stopped by the supervisor."""
    w = LostWhileAligning(seed=4)
    t = lambda: w.plant.t  # noqa: E731
    w.step([cmd(K.CONFIRM_ENTRY, t(), shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, t(), GOAL_PX)])
    w.step([cmd(K.START, t())])
    w.lost_from = t() + 0.2
    backoffs, out = [], None
    for _ in range(1000):
        out = w.step()
        if out.workflow.phase == "recover" and (not backoffs or backoffs[-1][1] != "recover"):
            backoffs.append((t() - w.lost_from, "recover", out.workflow.message))
        elif out.workflow.phase != "recover" and backoffs and backoffs[-1][1] == "recover":
            backoffs.append((t() - w.lost_from, out.workflow.phase, out.workflow.message))
        if out.workflow.state is TaskState.PAUSED:
            break
    starts = [b for b in backoffs if b[1] == "recover"]
    ps, nav = w.settings.workflow.perception, w.settings.workflow.navigation
    assert len(starts) == nav.max_recoveries and "needle not detected in the B-scan" in starts[0][2]
    assert ps.late_pause_s - 0.15 < starts[0][0] <= ps.late_pause_s + 0.1
    assert out.workflow.state is TaskState.PAUSED and "needle not detected in the B-scan" in out.workflow.message
    assert not w.stops


# 320 µm: far for the supervisor (300 µm, less two cycles of motion) but near for the workflow (350 µm).
@pytest.mark.parametrize("gap_m, pauses_after_s", [(1.0e-3, 4.0), (0.32e-3, 1.5), (0.2e-3, 1.5)])
def test_lowering_far_from_the_retina_tolerates_an_older_bscan(gap_m, pauses_after_s):
    """While lowering, a plane that lags the needle gives B-scans without the tip.  Far from the
    retina (>= far_clearance_m by the last trusted B-scan) the motion goes on until far_hold_s and then
    stands still for the plane to find the needle until the last B-scan that showed it is far_search_s
    old; near it, it holds still from hold_late_s, before the supervisor's 0.5 s limit, and pauses once
    that B-scan is late_pause_s old.  With no recovery left (before that, the pause is a back-off to look
    again)."""
    wf = _navigating(settings=NO_RECOVERY)
    retina = PlanarRetina(z_ilm0=P0[2] - gap_m, slope=np.zeros(2))
    d = KIN.needle_direction(Q0)
    good = retina.perceive(P0, d, 0.04)
    out = wf.step(0.04, _robot(0.04), _det(0.04, tip=(400.0, 300.0)), good)
    assert out.state is TaskState.NAVIGATE
    lost = replace(good, tip_px=None, base_px=None)
    t, paused_at, held_from = 0.04, None, None
    while t < 5.0 and paused_at is None:
        t = round(t + 0.04, 6)
        out = wf.step(t, _robot(t), _det(t, tip=(400.0, 300.0)), replace(lost, received_t=t))
        if out.state is TaskState.PAUSED:
            paused_at = t
            assert "needle not detected in the B-scan" in out.message
        elif out.target.mode is MotionMode.HOLD and held_from is None:
            held_from = t  # standing still first, so the plane can catch up before the supervisor's limit
            assert "holding for a fresh B-scan that shows the needle" in out.message
        elif held_from is not None:
            assert out.target.mode is MotionMode.HOLD, out.message  # once held, it never moves on the old B-scan
    assert paused_at is not None and pauses_after_s < paused_at - 0.04 <= pauses_after_s + 0.05
    hold_s = wf.s.perception.far_hold_s if gap_m > 0.5e-3 else wf.s.perception.hold_late_s
    assert held_from is not None and hold_s < held_from - 0.04 <= hold_s + 0.05


def test_resuming_on_an_old_bscan_holds_for_a_fresh_one_instead_of_pausing_again():
    """Paused while aligning because the B-scan lost the needle, the operator resumes (the microscope sees it): the trusted
    B-scan is still old, so the workflow holds up to late_pause_s for the plane to show the needle again,
    moves on once it does, and pauses only if it does not (rather than pausing again on the first cycle)."""
    ps = PerceptionSettings()
    for comes_back in (True, False):
        wf = _navigating(settings=NO_RECOVERY)  # no recovery left: the B-scan's loss pauses
        retina = PlanarRetina(z_ilm0=P0[2] - 0.2e-3, slope=np.zeros(2))
        good = retina.perceive(P0, KIN.needle_direction(Q0), 0.04)
        wf.step(0.04, _robot(0.04), _det(0.04, tip=(300.0, 250.0)), good)
        lost = replace(good, tip_px=None, base_px=None)
        t = 0.04
        while wf.state is TaskState.NAVIGATE:
            t = round(t + 0.04, 6)
            wf.step(t, _robot(t), _det(t, tip=(300.0, 250.0)), replace(lost, received_t=t))
        assert wf.state is TaskState.PAUSED and "needle not detected in the B-scan" in wf.message
        t = round(t + 0.04, 6)
        out = wf.step(t, _robot(t), _det(t, tip=(300.0, 250.0)), commands=[cmd(K.RESUME, t)])
        assert out.replies[0].accepted and out.state is TaskState.NAVIGATE
        t_resume, paused_at = t, None
        while t - t_resume < ps.late_pause_s + 0.3:
            t = round(t + 0.04, 6)
            fresh = comes_back and t - t_resume > 0.8
            out = wf.step(t, _robot(t), _det(t, tip=(300.0, 250.0)), replace(good if fresh else lost, received_t=t))
            if out.state is TaskState.PAUSED:
                paused_at = t
                break
            if not fresh:
                assert out.target.mode is MotionMode.HOLD, out.message
        if comes_back:
            assert paused_at is None and out.state is TaskState.NAVIGATE and out.target.mode is not MotionMode.HOLD
        else:
            assert paused_at is not None and ps.late_pause_s < paused_at - t_resume <= ps.late_pause_s + 0.1


def test_settings_refuse_a_workflow_far_clearance_below_the_supervisors():
    with pytest.raises(ValueError, match="far_clearance_m"):
        RobotSettings(workflow=WorkflowSettings(perception=PerceptionSettings(far_clearance_m=250e-6)))


def test_settings_refuse_a_workflow_far_staleness_beyond_the_supervisors():
    """Far from the retina the workflow may move on by an older B-scan only as long as the supervisor does."""
    with pytest.raises(ValueError, match="bscan_far_stale_s"):
        RobotSettings(workflow=WorkflowSettings(perception=PerceptionSettings(bscan_far_stale_s=2.0)))
    RobotSettings(workflow=WorkflowSettings(perception=PerceptionSettings(bscan_far_stale_s=1.0)))


def test_a_lost_bscan_stream_pauses_navigation_in_any_phase():
    """The OCT stopped: aligning needs no B-scan tip, but no B-scan at all for bscan_stream_lost_s pauses."""
    wf = _navigating()
    retina = PlanarRetina(z_ilm0=P0[2] - 1.0e-3, slope=np.zeros(2))
    wf.step(0.04, _robot(0.04), _det(0.04, tip=(300.0, 250.0)), retina.perceive(P0, KIN.needle_direction(Q0), 0.04))
    t = 0.04
    limit = wf.s.perception.bscan_stream_lost_s
    while t < limit:
        t = round(t + 0.04, 6)
        out = wf.step(t, _robot(t), _det(t, tip=(300.0, 250.0)))
        assert out.state is TaskState.NAVIGATE
    t = 0.04 + limit + 0.04
    out = wf.step(t, _robot(t), _det(t, tip=(300.0, 250.0)))
    assert out.state is TaskState.PAUSED and "no B-scan perception for" in out.message


def test_pause_resume_abort_and_new_trial():
    wf = _navigating()
    assert not wf.handle(cmd(K.RESUME, 0.03)).accepted
    assert wf.handle(cmd(K.PAUSE, 0.03)).accepted and wf.state is TaskState.PAUSED
    assert not wf.handle(cmd(K.PAUSE, 0.03)).accepted
    wf.step(0.04, _robot(0.04), _det(0.04), commands=[cmd(K.RESUME, 0.04)])
    assert wf.state is TaskState.NAVIGATE
    assert wf.handle(cmd(K.ABORT, 0.05)).accepted and wf.state is TaskState.ABORTED
    assert not wf.handle(cmd(K.ABORT, 0.05)).accepted
    assert not wf.handle(cmd(K.START, 0.05)).accepted
    assert wf.handle(cmd(K.NEW_TRIAL, 0.06)).accepted and wf.state is TaskState.WAIT_MICROSCOPE_GOAL
    assert wf.goal_px is None and wf.p_rcm is not None


def test_estop_latches_and_reset_leads_to_aborted():
    wf = _navigating()
    assert not wf.handle(cmd(K.RESET, 0.03)).accepted
    assert wf.handle(cmd(K.ESTOP, 0.03)).accepted and wf.state is TaskState.ESTOPPED
    for k in (K.RESUME, K.START, K.RETRACT, K.MICROSCOPE_GOAL):
        assert not wf.handle(cmd(k, 0.04, (10.0, 10.0))).accepted
    out = wf.step(0.05, _robot(0.05), _det(0.05))
    assert out.state is TaskState.ESTOPPED and out.target.mode is MotionMode.HOLD
    assert wf.handle(cmd(K.RESET, 0.06)).accepted and wf.state is TaskState.ABORTED


def test_auto_start_starts_on_a_valid_goal():
    from services.robot.logic.settings import WorkflowSettings

    wf = Workflow(WorkflowSettings(auto_start=True))
    wf.step(0.0, _robot(0.0), _det(0.0), commands=[cmd(K.CONFIRM_ENTRY, 0.0)])
    out = wf.step(0.02, _robot(0.02), _det(0.02), commands=[cmd(K.MICROSCOPE_GOAL, 0.02, (330.0, 250.0))])
    assert out.state is TaskState.NAVIGATE


def test_loop_estop_reaches_the_supervisor_and_reset_clears_both():
    loop = AutonomyLoop()
    loop.step(0.0, _robot(0.0), _det(0.0), commands=[cmd(K.CONFIRM_ENTRY, 0.0)])
    out = loop.step(0.02, _robot(0.02), _det(0.02), commands=[cmd(K.ESTOP, 0.02, note="pedal")])
    assert out.stop is not None and out.stop.code is StopCode.ESTOP
    assert out.workflow.state is TaskState.ESTOPPED and out.operating_state.value == "FAULT"
    out = loop.step(0.04, _robot(0.04), _det(0.04))
    assert out.stop.code is StopCode.ESTOP and np.all(out.command.qdot == 0)
    out = loop.step(0.06, _robot(0.06), _det(0.06), commands=[cmd(K.RESET, 0.06)])
    assert out.stop is None and out.workflow.state is TaskState.ABORTED
    assert out.operating_state.value == "PAUSED"


def test_loop_holds_with_zero_velocity_and_no_stops_while_waiting():
    """Waiting states hold still: no MPC corrections, so no B-scan is needed and no stop is raised."""
    loop = AutonomyLoop()
    plant = KinematicPlant(Q0, 0.02, seed=1)
    outs = [loop.step(plant.t, plant.measure(), _det(plant.t))]
    plant.apply(outs[-1].command.qdot)
    outs.append(loop.step(plant.t, plant.measure(), _det(plant.t), commands=[cmd(K.CONFIRM_ENTRY, plant.t)]))
    for _ in range(20):
        plant.apply(outs[-1].command.qdot)
        outs.append(loop.step(plant.t, plant.measure(), _det(plant.t)))
    assert outs[-1].workflow.state is TaskState.WAIT_MICROSCOPE_GOAL
    assert all(o.stop is None and o.mpc is None for o in outs)
    assert all(np.all(o.command.qdot == 0) for o in outs)
    assert outs[-1].operating_state.value == "ENABLED"


def test_loop_pauses_the_workflow_on_a_supervisor_stop():
    """A supervisor stricter on B-scan age than the workflow (0.05 s): aligning on one B-scan, the first
    slightly deeper correction after it is stopped, and the workflow pauses."""
    base = RobotSettings()
    loop = AutonomyLoop(replace(base, supervisor=replace(base.supervisor, bscan_stale_s=0.05)))
    plant = KinematicPlant(Q0, 0.02, seed=1)
    cam = SyntheticCamera(centre_m=P0[:2].copy())
    first = [cmd(K.CONFIRM_ENTRY, 0.0), cmd(K.MICROSCOPE_GOAL, 0.0, GOAL_PX), cmd(K.START, 0.0)]
    out = loop.step(plant.t, plant.measure(), cam.detect(plant.tip, plant.t), _far_bscan(0.0, 0.2e-3), first)
    assert [r.accepted for r in out.replies] == [True, True, True]
    for _ in range(100):
        if out.stop is not None:
            break
        plant.apply(out.command.qdot)
        out = loop.step(plant.t, plant.measure(), cam.detect(plant.tip, plant.t))
    assert out.stop is not None and out.stop.code is StopCode.STALE_BSCAN
    assert out.workflow.state is TaskState.PAUSED and "STALE_BSCAN" in out.workflow.message
    assert np.all(out.command.qdot == 0)


def test_estop_before_entry_resets_to_wait_entry():
    """A service that starts latched must not end up navigating without a sclera point."""
    wf = Workflow()
    assert wf.handle(cmd(K.ESTOP, 0.0, note="service started")).accepted  # before any robot state
    wf.step(0.02, _robot(0.02))
    assert wf.handle(cmd(K.RESET, 0.03)).accepted
    assert wf.state is TaskState.WAIT_ENTRY and wf.p_rcm is None
    assert not wf.handle(cmd(K.MICROSCOPE_GOAL, 0.04, (300.0, 200.0))).accepted


def test_events_are_delivered_once():
    wf = Workflow()
    out = wf.step(0.0, _robot(0.0), commands=[cmd(K.CONFIRM_ENTRY, 0.0)])
    assert [e.kind for e in out.events] == ["state", "accepted"]
    wf.output()  # a look from elsewhere (task-state publisher) does not consume them
    reply = wf.handle(cmd(K.MICROSCOPE_GOAL, 0.01, (300.0, 200.0)))  # between cycles
    assert reply.accepted
    out = wf.step(0.02, _robot(0.02))
    assert [e.kind for e in out.events] == ["goal", "accepted"]
    assert wf.step(0.04, _robot(0.04)).events == ()


def test_the_insertion_slows_before_the_rpe_instead_of_meeting_the_supervisors_look_ahead(trial):
    """The MPC's depth limit along the line stops the tip where it would be rpe_hold_m above the RPE."""
    ins = InsertionSettings()
    wf, outs = _rising(trial, [40.0, 40.0, 40.0, 30.0])
    lim = outs[-1].target.depth_limit
    u, o = wf.insertion.line_u, wf.insertion.line_o
    progress = float((wf.core.p - o) @ u)
    room = (wf.trust.rpe_clearance_now() - ins.rpe_hold_m) / max(abs(float(u[2])), 0.2)
    assert lim is not None and lim.offset == pytest.approx(float(u @ o) + progress + room)
    assert progress + room < wf.insertion.distance_m  # short of the goal: the tissue is closer than it


def test_the_axial_task_states_the_oct_holds_its_line_in_are_workflow_states():
    """The OCT service holds its scan line in ``TaskState.AXIAL_STATES`` (shared), named by the robot's workflow."""
    from services.robot.logic.workflow_core import TaskState as WorkflowState
    from shared.messages import TaskState as TaskStateMessage

    assert TaskStateMessage.AXIAL_STATES <= {s.value for s in WorkflowState}


def _abort_while_navigating(w: World) -> None:
    """Entry, goal and start, 0.8 s of navigation, then the operator aborts."""
    w.step([cmd(K.CONFIRM_ENTRY, w.plant.t, shaft_offset_m=0.012)])
    w.step([cmd(K.MICROSCOPE_GOAL, w.plant.t, GOAL_PX)])
    w.step([cmd(K.START, w.plant.t)])
    for _ in range(40):
        w.step()
    w.step([cmd(K.ABORT, w.plant.t)])


@pytest.mark.parametrize("ilm_below_m", [1.4e-3, 0.3e-3])
def test_a_retraction_with_nothing_inserted_rises_no_higher_than_its_clearance_above_the_ilm(ilm_below_m):
    """Aborted while navigating, far above the retina: rising min_retract_m more would take the needle out of
    the OCT's depth range for the next trial; the retraction stops where the tip is min_retract_m above the
    ILM (nothing to do from higher up), for as long as the last B-scan that showed the ILM is recent."""
    w = World(seed=1)
    w.retina.z_ilm0 += 0.6e-3 - ilm_below_m  # the ILM this far below the start
    t = lambda: w.plant.t  # noqa: E731
    _abort_while_navigating(w)
    for _ in range(150):  # 3 s held still: longer than the pose history
        out = w.step()
    assert out.workflow.state is TaskState.ABORTED
    z0 = float(w.plant.tip[2])
    above = z0 - float(w.retina.z_ilm(w.plant.tip[:2]))
    out = w.step([cmd(K.RETRACT, t())])
    done = w.run_until(TaskState.DONE, 400)
    rise = float(w.plant.tip[2]) - z0
    min_retract = w.settings.workflow.insertion.min_retract_m
    if above >= min_retract:
        assert "nothing to retract" in out.workflow.message and abs(rise) < 5e-6
    else:
        assert rise > 0.0 and float(w.plant.tip[2] - w.retina.z_ilm(w.plant.tip[:2])) == pytest.approx(
            min_retract, abs=30e-6
        )
    assert done.workflow.state is TaskState.DONE and not w.stops


def test_a_retraction_without_a_recent_bscan_of_the_ilm_goes_the_whole_way():
    """No B-scan that showed the ILM within retract_ilm_age_s: nothing is known of the clearance, so the
    retraction goes min_retract_m along the axis."""
    w = World(seed=2)
    t = lambda: w.plant.t  # noqa: E731
    _abort_while_navigating(w)
    sense = w.sense
    w.sense = lambda: (sense()[0], None)  # type: ignore[method-assign]  # no more B-scans
    trust = w.loop.workflow.trust
    assert trust.ilm_z is not None
    trust.ilm_z = (trust.ilm_z[0], trust.ilm_z[1] - w.settings.workflow.insertion.retract_ilm_age_s - 1.0)
    out = w.step([cmd(K.RETRACT, t())])
    assert f"retracting {w.settings.workflow.insertion.min_retract_m * 1e6:.0f} µm" in out.workflow.message


def test_a_new_trial_forgets_the_motion_checks_reference_and_static_spots():
    """Between trials the needle was retracted and the microscope may have moved: the previous trial's
    reference detection and the spots it found standing still say nothing about the next one."""
    wf = _navigating()
    motion = wf.trust.motion
    assert motion.check(np.array([320.0, 240.0]), P0, 0.03) is None  # the reference
    assert motion.check(np.array([100.0, 100.0]), P0, 0.04) is not None  # a jump: refused, in a run
    motion._static.append(motion._run[-1])
    assert wf.handle(cmd(K.ABORT, 0.05)).accepted
    assert wf.handle(cmd(K.NEW_TRIAL, 0.06)).accepted
    assert motion._ref is None and motion._static == [] and motion._run == []


def test_the_hover_follows_the_retina_while_waiting_for_the_bscan_goal():
    """Breathing lifts the retina 40 µm and lowers it 40 µm below where it was while the operator picks
    the B-scan goal: the tip stays about hover_m above the ILM, and no supervisor stop."""
    w = World(seed=4)
    w.navigate_to_hover()
    hover, z0 = w.settings.workflow.navigation.hover_m, w.retina.z_ilm0
    stops0, gaps = len(w.stops), []
    for z in list(np.linspace(0.0, 40e-6, 50)) + [40e-6] * 50 + list(np.linspace(40e-6, -40e-6, 100)) + [-40e-6] * 60:
        w.retina.z_ilm0 = z0 + z
        out = w.step()
        assert out.workflow.state is TaskState.WAIT_BSCAN_GOAL
        gaps.append(float(w.plant.tip[2] - w.retina.z_ilm(w.plant.tip[:2])))
    assert len(w.stops) == stops0
    assert min(gaps) > 0.5 * hover and abs(gaps[-1] - hover) < 8e-6, (min(gaps), gaps[-1])
