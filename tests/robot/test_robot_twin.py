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

    def __init__(self, eye: str = "eye1", seed: int = 0, eye_motion: bool = False, det_noise_px: float = 0.3,
                 row_noise_px: float = 0.7, latency_s: float = 0.04, det_period_s: float = 1 / 15,
                 bscan_period_s: float = 1 / 15, settings: RobotSettings | None = None, assisted: bool = False) -> None:
        overrides = {} if eye_motion else {"eye_motion": {"breathing_amp_m": 0.0, "drift_amp_m": 0.0}}
        self.clock = SimClock(0.0)
        self.rig = Rig(load_twin_config(**overrides), eye=eye)
        self.robot = make_robot("sim", clock=self.clock, seed=seed, eye=eye, rig=self.rig)
        self.hub = LocalHub()
        settings = settings or RobotSettings()
        # The twin starts with the needle already rcm_back_m through the sclera.
        settings = replace(settings, workflow=replace(settings.workflow, entry_offset_m=self.rig.cfg.rcm_back_m))
        bus = LocalBus("robot", self.hub, clock=self.clock)
        self.node: RobotNode | AssistedNode = (AssistedNode(bus, self.robot, settings, publish_truth=False) if assisted
                                               else RobotNode(bus, self.robot, settings, publish_truth=False))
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
        geo = m.ScanGeometry(v0=v0, dv=dv, aline_spacing_m=float(np.linalg.norm(self.rig.galvo.G @ dv)) * 2.0 / n,
                             depth_spacing_m=o.depth_spacing_m, n_alines=n, n_depth=o.n_depth,
                             start_time=t_mid - 0.0025, end_time=t_mid + 0.0025, tracking=True)
        valid = np.isfinite(lab.ilm_row) & np.isfinite(lab.rpe_row)
        tip = lab.tip_px + np.array([0.5, self.row_noise_px]) * self.rng.normal(0.0, 1.0, 2)
        msg = m.BScanPerception(tip_px=tip, base_px=lab.base_px, tool_confidence=0.9 if lab.visible else 0.0,
                                tool_visible=lab.visible and bool(np.isfinite(lab.base_px).all()),
                                ilm_row=np.where(valid, lab.ilm_row, np.nan).astype(np.float32),
                                rpe_row=np.where(valid, lab.rpe_row, np.nan).astype(np.float32),
                                layer_valid=valid, geometry=geo)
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
        return pose.focal_plane_point(ab) + (float(col_row[1]) * o.depth_spacing_m - o.zero_delay_above_focus_m) \
            * pose.Rwc[:, 2]

    def true_tip_px(self) -> np.ndarray:
        return microscope_label(self.rig, self.robot.truth_now()).tip_px

    def true_height_above_ilm_m(self) -> float:
        return -float(self.robot.truth_now().depth_below_ilm)
