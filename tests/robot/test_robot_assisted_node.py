"""The robot-assisted baseline node on an in-process bus: its states, goals, e-stop and supervisor.

The world is the logic's synthetic one (``eyesurg.sim.plant``: a camera with an unknown
rotation and a planar retina), turned into bus messages; the twin-based trials are in
``test_robot_twin.py``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from robot_fakes import FakeDriver

from eyesurg.sim.plant import PlanarRetina, SyntheticCamera
from eyesurg.sim.surgeon import simulated_surgeon
from services.robot.assisted_node import AssistedNode
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.settings import RobotSettings, SupervisorSettings
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock

KIN = Kinematics()
Q0 = np.zeros(5)
P0 = KIN.tip(Q0)
DT = 0.02
GOAL = (372.0, 205.0)


class World:
    def __init__(self, p_rcm: np.ndarray | None = None, seed: int = 0) -> None:
        self.clock = SimClock(0.0)
        self.hub = LocalHub()
        self.driver = FakeDriver(self.clock)
        settings = RobotSettings()  # the needle is 12 mm through the sclera when entry is confirmed
        settings = replace(settings, workflow=replace(settings.workflow, entry_offset_m=0.012))
        self.node = AssistedNode(
            LocalBus("robot", self.hub, clock=self.clock),
            self.driver,
            settings,
            KIN,
            hand=simulated_surgeon,
            p_rcm=p_rcm,
        )
        self.ui = LocalBus("ui", self.hub, clock=self.clock)
        self.perc = LocalBus("inference", self.hub, clock=self.clock)
        self.state_sub = self.ui.subscribe(tp.ROBOT_STATE)
        self.cmd_sub = self.ui.subscribe(tp.ROBOT_COMMAND, latest_only=False)
        self.task_sub = self.ui.subscribe(tp.TASK_STATE)
        self.stop_sub = self.ui.subscribe(tp.SUPERVISOR_STOP, latest_only=False)
        self.volume_sub = self.ui.subscribe(tp.VOLUME_REQUEST, latest_only=False)
        self.cam = SyntheticCamera(centre_m=P0[:2].copy())
        self.retina = PlanarRetina(z_ilm0=P0[2] - 0.6e-3, slope=np.zeros(2))
        self.rng = np.random.default_rng(seed)
        self.k = 0
        self.task: m.TaskState | None = None
        self.states: list[str] = []
        self.bscans = True

    @property
    def tip(self) -> np.ndarray:
        return KIN.tip(self.driver.q)

    def bscan(self) -> m.BScanPerception:
        b = self.retina.perceive(self.tip, KIN.needle_direction(self.driver.q), self.clock.now(), 0.3, self.rng)
        g = b.geometry
        return m.BScanPerception(
            tip_px=np.asarray(b.tip_px, float),
            base_px=np.asarray(b.base_px, float),
            tool_confidence=0.9,
            tool_visible=True,
            ilm_row=b.ilm_row.astype(np.float32),
            rpe_row=b.rpe_row.astype(np.float32),
            layer_valid=b.layer_valid.copy(),
            geometry=m.ScanGeometry(
                aline_spacing_m=g.aline_spacing_m,
                depth_spacing_m=g.depth_spacing_m,
                n_alines=g.n_alines,
                n_depth=g.n_depth,
            ),
        )

    def step(self) -> None:
        self.clock.advance(DT)
        if self.k % 2 == 0:
            d = self.cam.detect(self.tip, self.clock.now(), 0.2, self.rng)
            self.perc.publish(
                tp.TOOL_DETECTION,
                m.ToolDetection(
                    tip_px=np.asarray(d.tip_px, float),
                    base_px=np.asarray(d.base_px, float),
                    confidence=0.95,
                    visible=True,
                ),
            )
        if self.bscans and self.k % 4 == 0:
            self.perc.publish(tp.BSCAN_PERCEPTION, self.bscan())
        self.k += 1
        self.node.control_step()
        t = self.task_sub.latest()
        if t is not None:
            self.task = t
            if not self.states or self.states[-1] != t.state:
                self.states.append(t.state)

    def run_until(self, state: str, steps: int) -> bool:
        for _ in range(steps):
            self.step()
            if self.node.state == state:
                return True
        return False

    def goal(self, view: str, px) -> m.GoalReply:
        return self.ui.query(tp.GOAL, m.Goal(view=view, px=np.asarray(px, float)), m.GoalReply)


def test_states_goals_and_a_whole_trial():
    w = World()
    w.step()
    assert w.task.state == "wait_entry" and "confirm entry" in w.task.waiting_for
    st = w.state_sub.latest()
    assert st.mode == "assist" and not st.estop
    assert not w.goal("bscan", (128.0, 500.0)).accepted  # no microscope goal yet
    assert w.node.command("confirm_entry").accepted
    assert not w.node.command("confirm_entry").accepted  # once
    w.step()
    assert not w.goal("microscope", (-3.0, 10.0)).accepted
    reply = w.goal("microscope", GOAL)
    assert reply.accepted, reply.message
    assert w.run_until("wait_bscan_goal", 1500)
    nav_err_px = float(np.linalg.norm(w.cam.project(w.tip) - GOAL))
    b = w.bscan()
    col = float(b.tip_px[0])
    ilm = float(b.ilm_row[int(round(col))])
    assert not w.node.set_bscan_goal(col, ilm - 5.0).accepted  # above the ILM
    goal_row = ilm + 80e-6 / b.geometry.depth_spacing_m
    assert w.node.set_bscan_goal(col, goal_row).accepted
    assert w.run_until("assist_hold", 1000)
    w.step()
    requests = [w.volume_sub.recv(timeout=None) for _ in range(2)]
    assert requests[0] is not None and requests[1] is None  # one C-scan for the insertion error
    assert not w.goal("microscope", GOAL).accepted  # too late to change the navigation goal
    assert w.node.command("retract").accepted
    assert w.run_until("done", 1000)
    assert w.states == [
        "wait_entry",
        "wait_microscope_goal",
        "assist_navigate",
        "wait_bscan_goal",
        "assist_insert",
        "assist_hold",
        "assist_retract",
        "done",
    ]
    assert 0.5 < nav_err_px < 10.0  # a person: close, not the autonomous servo's sub-pixel
    w.step()
    assert {"assist_navigate", "assist_insert"} <= set(w.task.durations_s)
    assert w.state_sub.latest().rcm_error_m < 10e-6  # pivoting about the recorded sclera point
    assert w.tip[2] > w.retina.z_ilm(w.tip[:2])  # out of the retina again


def test_a_given_sclera_point_skips_wait_entry():
    rcm = P0 - 0.012 * KIN.needle_direction(Q0)
    w = World(p_rcm=rcm)
    w.step()
    assert w.task.state == "wait_microscope_goal"
    assert not w.node.command("confirm_entry").accepted
    assert not w.node.command("start").accepted  # autonomous-only actions are refused with a message
    assert "robot-assisted" in w.node.message
    np.testing.assert_allclose(w.state_sub.latest().rcm_m, rcm)


def test_estop_holds_at_once_latches_and_reset_regrips():
    w = World(p_rcm=P0 - 0.012 * KIN.needle_direction(Q0))
    w.node.set_microscope_goal(GOAL)
    for _ in range(60):
        w.step()
    assert w.node.state == "assist_navigate"
    holds = w.driver.holds
    w.ui.publish(tp.ESTOP, m.EStop(engaged=True, reason="test"))
    assert w.driver.holds == holds + 1
    for _ in range(20):
        w.step()
    assert w.task.state == "estopped" and "reset the e-stop" in w.task.waiting_for
    stops = []
    while (s := w.stop_sub.recv(timeout=None)) is not None:
        stops.append(s)
    assert any(s.code == "ESTOP" and s.latched for s in stops)
    assert w.state_sub.latest().estop
    np.testing.assert_array_equal(w.driver.qdot, np.zeros(5))
    assert not w.node.set_microscope_goal((300.0, 200.0)).accepted
    assert w.node.command("reset").accepted
    p = w.tip.copy()
    w.step()
    w.step()
    # The hand re-settled on the handle: no lurch from force stored while the robot was held.
    assert np.linalg.norm(w.tip - p) < 2 * DT * 1e-3
    assert w.node.state == "assist_navigate"


def test_the_operator_cannot_push_deeper_without_a_fresh_bscan():
    """Every command passes the supervisor: with the B-scans gone, motion along the beam stops once the
    last B-scan is older than the far-from-tissue allowance, and never comes within the far clearance
    (300 µm) of the retina it showed."""
    w = World(p_rcm=P0 - 0.012 * KIN.needle_direction(Q0))
    w.node.set_microscope_goal(GOAL)
    for _ in range(50):
        w.step()
    w.bscans = False
    while w.cmd_sub.recv(timeout=None) is not None:
        pass
    codes = set()
    for _ in range(100):
        w.step()
        while (s := w.stop_sub.recv(timeout=None)) is not None:
            codes.add(s.code)
    assert "STALE_BSCAN" in codes
    sup = SupervisorSettings()
    assert w.tip[2] - w.retina.z_ilm(w.tip[:2]) > sup.far_clearance_m - 20e-6
    deeper = []
    while (c := w.cmd_sub.recv(timeout=None)) is not None:
        deeper.append(float(KIN.tip_velocity(w.driver.q, c.qd)[2]))
    late = int((sup.far_stale_s + 0.2) / DT)
    assert min(deeper[late:]) > -1e-6
