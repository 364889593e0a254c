"""The robot node against the digital twin: controller and twin geometry must agree.

``RobotNode`` drives the twin's ``SimRobot`` over an in-process ``LocalBus`` on a ``SimClock``.
Perception is replaced by a test stand-in that publishes ``ToolDetection`` / ``BScanPerception``
built from the twin's ground-truth labels (``shared.twin.truth``) plus noise and latency, with the
B-scan placed along the needle the way the OCT service does it (centred ahead of the tip on the
detected axis, voltages from the galvo's linear map ``X = R V + T``).  Only the stand-in reads
truth; the node sees bus messages, as in the live system.

What is checked, with the true geometry: navigation converges to the clicked microscope goal (true
projection within 2 px), the tip stops ~30 µm above the true ILM, insertion reaches a subretinal
goal without passing the RPE, and the RCM error stays small.  This exercises the parts the
logic's own tests cannot: the twin's start pose, joint limits, camera tilt and rotation (unknown
to the controller), servo lag, encoder quantisation and the needle indenting the tissue.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from eyesurg.sim.surgeon import simulated_surgeon
from eyesurg.trials import metrics as mt
from services.robot.assisted_node import AssistedNode
from services.robot.logic.settings import RobotSettings
from services.robot.node import RobotNode
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock
from shared.devices import make_robot
from shared.twin.config import load_twin_config
from shared.twin.rig import Rig
from shared.twin.truth import bscan_label, microscope_label

SCAN_LENGTH_M = 512 * 5.3e-6
MICROSCOPE_PX_M = 13.6e-6
CONTROL_DT = 0.02


class TwinStandIn:
    """Twin + robot node + a truth-based perception stand-in, advanced in lockstep on a SimClock."""

    def __init__(
        self,
        eye: str = "eye1",
        seed: int = 0,
        eye_motion: bool | str = False,
        det_noise_px: float = 0.3,
        row_noise_px: float = 0.7,
        latency_s: float = 0.04,
        det_period_s: float = 1 / 15,
        bscan_period_s: float = 1 / 15,
        settings: RobotSettings | None = None,
        assisted: bool = False,
    ) -> None:
        # eye_motion: True (the rig's breathing and drift), "drift" (no breathing) or False (still)
        overrides = (
            {"eye_motion": {"breathing_amp_m": 0.0, "drift_amp_m": 0.0}}
            if not eye_motion
            else {"eye_motion": {"breathing_amp_m": 0.0}}
            if eye_motion == "drift"
            else {}
        )
        self.clock = SimClock(0.0)
        self.rig = Rig(load_twin_config(**overrides), eye=eye)
        self.robot = make_robot("sim", clock=self.clock, seed=seed, eye=eye, rig=self.rig)
        self.hub = LocalHub()
        settings = settings or RobotSettings()
        # The twin starts with the needle already rcm_back_m through the sclera.
        settings = replace(settings, workflow=replace(settings.workflow, entry_offset_m=self.rig.cfg.rcm_back_m))
        bus = LocalBus("robot", self.hub, clock=self.clock)
        self.node: RobotNode | AssistedNode = (
            AssistedNode(bus, self.robot, settings, hand=simulated_surgeon)
            if assisted
            else RobotNode(bus, self.robot, settings)
        )
        self.samples: list[tuple[float, str, np.ndarray, np.ndarray]] = []  # (t, task state, tip, needle dir)
        self.perc = LocalBus("inference", self.hub, clock=self.clock)
        self.ui = LocalBus("ui", self.hub, clock=self.clock)
        self.task_sub = self.ui.subscribe(tp.TASK_STATE)
        self.stop_sub = self.ui.subscribe(tp.SUPERVISOR_STOP, latest_only=False)
        self.det_pub = self.perc.publisher(tp.TOOL_DETECTION)
        self.bscan_pub = self.perc.publisher(tp.BSCAN_PERCEPTION)
        self.rng = np.random.default_rng(seed)
        self.det_noise_px, self.row_noise_px, self.latency_s = det_noise_px, row_noise_px, latency_s
        self.det_period_s, self.bscan_period_s = det_period_s, bscan_period_s
        self._next_det = self._next_bscan = 0.0
        self.galvo_R, self.galvo_T = self.rig.galvo_RT()
        self.scan: tuple[np.ndarray, np.ndarray] | None = None
        self.last_label = None
        self.task: m.TaskState | None = None
        self.stops: list[str] = []
        self.rcm_max_m = 0.0
        self.below_rpe = False

    # ---- the perception stand-in (the only reader of truth) ----------------------------------
    def _publish_detection(self, t: float) -> None:
        t_cap = t - self.latency_s
        lab = microscope_label(self.rig, self.robot.truth_at(t_cap))
        tip = lab.tip_px + self.rng.normal(0.0, self.det_noise_px, 2)
        base = lab.base_px + self.rng.normal(0.0, self.det_noise_px, 2)
        msg = m.ToolDetection(tip_px=tip, base_px=base, confidence=0.95 if lab.visible else 0.0, visible=lab.visible)
        msg.header.capture_time = t_cap
        self.det_pub.put(msg)
        if lab.visible:  # the OCT re-centres its scan on the detected needle (scan planner, eqs. 7-10)
            axis = (lab.tip_px - lab.base_px) / np.linalg.norm(lab.tip_px - lab.base_px)
            length_px = SCAN_LENGTH_M / MICROSCOPE_PX_M
            centre = lab.tip_px + 0.25 * length_px * axis
            v0 = np.linalg.solve(self.galvo_R, centre - self.galvo_T)
            dv = np.linalg.solve(self.galvo_R, 0.5 * length_px * axis)
            self.scan = self.rig.galvo.clamp_scan(v0, dv)

    def _publish_bscan(self, t: float) -> None:
        if self.scan is None:
            return
        v0, dv = self.scan
        n = 512
        t_mid = t - self.latency_s
        lab = bscan_label(self.rig, self.robot.truth_at(t_mid), v0, dv, n, t_mid)
        self.last_label, self.label_scan = lab, (v0, dv)
        o = self.rig.cfg.oct
        geo = m.ScanGeometry(
            v0=v0,
            dv=dv,
            aline_spacing_m=float(np.linalg.norm(self.rig.galvo.G @ dv)) * 2.0 / n,
            depth_spacing_m=o.depth_spacing_m,
            n_alines=n,
            n_depth=o.n_depth,
            start_time=t_mid - 0.0025,
            end_time=t_mid + 0.0025,
            tracking=True,
        )
        valid = np.isfinite(lab.ilm_row) & np.isfinite(lab.rpe_row)
        tip = lab.tip_px + np.array([0.5, self.row_noise_px]) * self.rng.normal(0.0, 1.0, 2)
        msg = m.BScanPerception(
            tip_px=tip,
            base_px=lab.base_px,
            tool_confidence=0.9 if lab.visible else 0.0,
            tool_visible=lab.visible and bool(np.isfinite(lab.base_px).all()),
            ilm_row=np.where(valid, lab.ilm_row, np.nan).astype(np.float32),
            rpe_row=np.where(valid, lab.rpe_row, np.nan).astype(np.float32),
            layer_valid=valid,
            geometry=geo,
        )
        msg.header.capture_time = t_mid
        self.bscan_pub.put(msg)

    # ---- lockstep ----------------------------------------------------------------------------
    def step(self) -> None:
        self.clock.advance(CONTROL_DT)
        t = self.clock.now()
        if t >= self._next_det - 1e-9:
            self._publish_detection(t)
            self._next_det += self.det_period_s
        if t >= self._next_bscan - 1e-9:
            self._publish_bscan(t)
            self._next_bscan += self.bscan_period_s
        self.node.control_step()
        task = self.task_sub.latest()
        if task is not None:
            self.task = task
        while (stop := self.stop_sub.recv(timeout=None)) is not None:
            self.stops.append(stop.code)
        truth = self.robot.truth_now()
        self.below_rpe |= truth.below_rpe
        self.samples.append((t, self.state, np.asarray(truth.tip), np.asarray(truth.direction)))
        rcm = self.node.loop.p_rcm if isinstance(self.node, AssistedNode) else self.node.loop.workflow.p_rcm
        if rcm is not None:
            self.rcm_max_m = max(self.rcm_max_m, self.robot.model.rcm_error(np.asarray(truth.q), rcm))

    @property
    def state(self) -> str:
        return self.task.state if self.task is not None else ""

    def run_until(self, states: tuple[str, ...], timeout_s: float) -> bool:
        t_end = self.clock.now() + timeout_s
        while self.clock.now() < t_end:
            self.step()
            if self.state in states:
                return True
        return False

    def run_for(self, seconds: float) -> None:
        for _ in range(int(round(seconds / CONTROL_DT))):
            self.step()

    # ---- what the evaluation (and a person choosing goals) sees --------------------------------
    def bscan_goal_on_axis(self, above_rpe_m: float) -> np.ndarray | None:
        """A B-scan pixel on the needle's axis beyond the tip, ``above_rpe_m`` above the true RPE."""
        lab = self.last_label
        if lab is None or not lab.visible or not np.isfinite(lab.base_px).all():
            return None
        u = (lab.tip_px - lab.base_px) / np.linalg.norm(lab.tip_px - lab.base_px)
        above_px = above_rpe_m / self.rig.cfg.oct.depth_spacing_m
        for s in np.arange(1.0, 600.0, 0.5):
            p = lab.tip_px + s * u
            c = int(round(p[0]))
            if not (0 <= c < len(lab.rpe_row)) or not np.isfinite(lab.rpe_row[c]):
                return None
            if p[1] >= lab.rpe_row[c] - above_px:
                return p
        return None

    def bscan_point_m(self, col_row: np.ndarray) -> np.ndarray:
        """Robot-frame point of a pixel of the latest B-scan (inverse of ``truth.scan_coordinates``)."""
        v0, dv = self.label_scan
        pose = self.rig.camera_pose()
        o = self.rig.cfg.oct
        t = -1.0 + (2.0 * float(col_row[0]) + 1.0) / 512
        ab = self.rig.galvo.beam(v0 + t * dv)
        return (
            pose.focal_plane_point(ab)
            + (float(col_row[1]) * o.depth_spacing_m - o.zero_delay_above_focus_m) * pose.Rwc[:, 2]
        )

    def true_tip_px(self) -> np.ndarray:
        return microscope_label(self.rig, self.robot.truth_now()).tip_px

    def true_height_above_ilm_m(self) -> float:
        return -float(self.robot.truth_now().depth_below_ilm)


# ---- trials ------------------------------------------------------------------------------------


def autonomous_trial(s: TwinStandIn, goal_offset_px: tuple[float, float], above_rpe_m: float = 25e-6) -> dict:
    """Entry, microscope goal, navigation, B-scan goal, insertion, retraction; what the truth says."""
    out: dict = {}
    s.run_for(0.3)
    out["entry"] = s.node.command("confirm_entry")
    s.run_for(0.2)
    goal = s.true_tip_px() + np.asarray(goal_offset_px, float)
    out["goal_reply"] = s.ui.query(tp.GOAL, m.Goal(view="microscope", px=goal), m.GoalReply)
    out["start"] = s.node.command("start")
    out["navigated"] = s.run_until(("wait_bscan_goal",), 60.0)
    out["nav_t"] = s.clock.now()
    out["nav_err_px"] = float(np.linalg.norm(s.true_tip_px() - goal))
    out["hover_m"] = s.true_height_above_ilm_m()
    s.run_for(0.2)
    out["state_after_nav"] = s.state
    bgoal = s.bscan_goal_on_axis(above_rpe_m)
    out["bscan_goal"] = bgoal
    if bgoal is None:
        return out
    goal_m = s.bscan_point_m(bgoal)
    out["bscan_goal_reply"] = s.ui.query(tp.GOAL, m.Goal(view="bscan", px=bgoal), m.GoalReply)
    s.node.command("start")
    out["inserted"] = s.run_until(("inject",), 30.0)
    s.run_for(0.3)
    truth = s.robot.truth_now()
    out["insert_err_m"] = float(np.linalg.norm(np.asarray(truth.tip) - goal_m))
    out["punctured"] = truth.punctured
    out["depth_in_tissue_m"] = truth.depth_in_tissue
    out["retract"] = s.node.command("retract")
    out["retracted"] = s.run_until(("done",), 30.0)
    out["final_height_m"] = s.true_height_above_ilm_m()
    out["below_rpe"] = s.below_rpe
    out["rcm_max_m"] = s.rcm_max_m
    out["stops"] = list(s.stops)
    return out


def assisted_trial(s: TwinStandIn, rng: np.random.Generator) -> dict:
    """The robot-assisted baseline: the simulated operator navigates and inserts by hand."""
    out: dict = {}
    s.run_for(0.3)
    out["entry"] = s.node.command("confirm_entry")
    s.run_for(0.3)
    tip = s.true_tip_px()
    while True:  # as the trials harness chooses goals: 40-110 px from the tip, away from the border
        r, a = rng.uniform(40.0, 110.0), rng.uniform(0.0, 2 * np.pi)
        goal = tip + r * np.array([math.cos(a), math.sin(a)])
        if 70 <= goal[0] <= 570 and 70 <= goal[1] <= 410:
            break
    out["goal_reply"] = s.node.set_microscope_goal(goal)
    out["navigated"] = s.run_until(("wait_bscan_goal",), 60.0)
    s.run_for(0.3)
    out["nav_um"] = float(np.linalg.norm(s.true_tip_px() - goal)) * 13.6
    bgoal = s.bscan_goal_on_axis(rng.uniform(15e-6, 35e-6))
    out["bscan_goal_reply"] = s.node.set_bscan_goal(*bgoal)
    n0 = len(s.samples)
    out["inserted"] = s.run_until(("assist_hold",), 30.0)
    ins = [(p, d) for _, st, p, d in s.samples[n0:] if st == "assist_insert"]
    tips, d0 = np.array([p for p, _ in ins]), ins[0][1]
    out["ade_um"], out["fde_um"] = mt.ade_fde_um(tips, tips[0], d0, max(float((tips[-1] - tips[0]) @ d0), 0.0))
    s.run_for(0.5)
    out["retract"] = s.node.command("retract")
    out["retracted"] = s.run_until(("done",), 30.0)
    out["below_rpe"] = s.below_rpe
    out["rcm_max_m"] = s.rcm_max_m
    out["stops"] = set(s.stops)
    return out


# ---- autonomous ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trial():
    """One autonomous trial on eye1, the eye held still (the geometry check)."""
    return autonomous_trial(TwinStandIn(eye="eye1", seed=0), (60.0, -70.0))


def _check_navigation(r: dict) -> None:
    assert r["entry"].accepted and r["goal_reply"].accepted and r["start"].accepted
    assert r["navigated"] and r["state_after_nav"] == "wait_bscan_goal"
    assert r["nav_err_px"] < 2.0  # the true projection of the tip, against the clicked goal
    assert abs(r["hover_m"] - 30e-6) < 8e-6  # above the true (undeformed) ILM


def _check_insertion(r: dict) -> None:
    assert r["bscan_goal_reply"].accepted, r["bscan_goal_reply"].message
    assert r["inserted"]
    assert r["insert_err_m"] < 30e-6  # true tip vs the clicked subretinal point
    assert r["punctured"] and r["depth_in_tissue_m"] > 0.0
    assert not r["below_rpe"]
    assert r["retract"].accepted and r["retracted"]
    assert r["final_height_m"] > 100e-6  # out of the retina again
    assert r["rcm_max_m"] < 10e-6
    assert r["stops"] == []  # the controller never needed the supervisor


def test_twin_navigation_reaches_the_clicked_goal_30um_above_the_ilm(trial):
    _check_navigation(trial)


def test_twin_insertion_reaches_the_subretinal_goal_without_passing_the_rpe(trial):
    _check_insertion(trial)


@pytest.mark.slow
@pytest.mark.parametrize(
    "eye,seed,offset", [("eye2", 1, (-90.0, 40.0)), ("eye3", 2, (30.0, 100.0)), ("eye1", 3, (-60.0, -80.0))]
)
def test_twin_trials_with_eye_drift(eye, seed, offset):
    """Other eyes and goal directions, the eye drifting laterally (no breathing: see the report)."""
    r = autonomous_trial(TwinStandIn(eye=eye, seed=seed, eye_motion="drift"), offset)
    _check_navigation(r)
    _check_insertion(r)


# ---- robot-assisted baseline ---------------------------------------------------------------------


def test_twin_assisted_trial_completes_through_the_supervisor():
    s = TwinStandIn(eye="eye1", seed=0, eye_motion=True, assisted=True)
    r = assisted_trial(s, np.random.default_rng(100))
    assert r["entry"].accepted and r["goal_reply"].accepted and r["bscan_goal_reply"].accepted
    assert r["navigated"] and r["inserted"] and r["retracted"]
    assert 1.0 < r["nav_um"] / 13.6 < 15.0  # less precise than the autonomous servo, not lost
    assert not r["below_rpe"]
    assert r["rcm_max_m"] < 10e-6  # the cooperative controller's virtual RCM
    assert r["stops"] <= {"DEPTH_ILM", "DEPTH_RPE", "DEPTH_GOAL"}  # the supervisor held the hand back


@pytest.mark.slow
def test_twin_assisted_baseline_is_plausible_against_the_paper():
    """Paper: robot-assisted 2D navigation error 59 ± 19 µm; insertion ADE / FDE in the hundreds."""
    rs = [
        assisted_trial(
            TwinStandIn(
                eye=("eye1", "eye2", "eye3")[k % 3],
                seed=k,
                eye_motion=True,
                assisted=True,
                settings=replace(RobotSettings(), assist=replace(RobotSettings().assist, seed=k)),
            ),
            np.random.default_rng(100 + k),
        )
        for k in range(12)
    ]
    assert all(r["navigated"] and r["inserted"] and r["retracted"] for r in rs)
    assert not any(r["below_rpe"] for r in rs)
    nav = np.array([r["nav_um"] for r in rs])
    assert 40.0 < nav.mean() < 80.0 and 10.0 < nav.std() < 40.0
    assert np.mean([r["fde_um"] for r in rs]) > 100.0
    assert np.mean([r["ade_um"] for r in rs]) > 60.0
