"""The robot node and service shell on an in-process bus: message conversion, goal queries, e-stop,
the realignment hysteresis, staleness, and the service's restart semantics (start latched)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from robot_fakes import FakeDriver

from services.robot.logic.kinematics import Kinematics
from services.robot.logic.settings import RobotSettings
from services.robot.node import RobotNode
from services.robot.service import RobotService, RobotServiceSettings
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock

KIN = Kinematics()
DT = 0.02
GOAL = np.array([320.0, 240.0])


class Rig:
    def __init__(self, settings: RobotSettings | None = None) -> None:
        self.clock = SimClock(0.0)
        self.hub = LocalHub()
        self.driver = FakeDriver(self.clock)
        self.node = RobotNode(
            LocalBus("robot", self.hub, clock=self.clock), self.driver, settings or RobotSettings(), KIN
        )
        self.ui = LocalBus("ui", self.hub, clock=self.clock)
        self.perc = LocalBus("inference", self.hub, clock=self.clock)
        self.state_sub = self.ui.subscribe(tp.ROBOT_STATE)
        self.cmd_sub = self.ui.subscribe(tp.ROBOT_COMMAND)
        self.task_sub = self.ui.subscribe(tp.TASK_STATE)
        self.stop_sub = self.ui.subscribe(tp.SUPERVISOR_STOP, latest_only=False)
        self.task: m.TaskState | None = None

    def step(self, tip_px: np.ndarray | None = None, bscan: bool = True) -> None:
        self.clock.advance(DT)
        if tip_px is not None:
            self.perc.publish(
                tp.TOOL_DETECTION,
                m.ToolDetection(
                    tip_px=np.asarray(tip_px, float),
                    base_px=np.asarray(tip_px, float) - [50.0, 0.0],
                    confidence=0.95,
                    visible=True,
                ),
            )
        if bscan:  # needle far above a flat retina
            n = 512
            self.perc.publish(
                tp.BSCAN_PERCEPTION,
                m.BScanPerception(
                    tip_px=np.array([128.0, 100.0]),
                    base_px=np.array([30.0, 20.0]),
                    tool_confidence=0.9,
                    tool_visible=True,
                    ilm_row=np.full(n, 600.0, np.float32),
                    rpe_row=np.full(n, 680.0, np.float32),
                    layer_valid=np.ones(n, bool),
                    geometry=m.ScanGeometry(n_alines=n),
                ),
            )
        self.node.control_step()
        t = self.task_sub.latest()
        if t is not None:
            self.task = t

    def goal(self, view: str, px) -> m.GoalReply:
        return self.ui.query(tp.GOAL, m.Goal(view=view, px=np.asarray(px, float)), m.GoalReply)

    def navigating(self) -> None:
        start = GOAL + 8.0  # close enough that later detections at the goal agree with the (still) robot
        self.step(start)
        assert self.node.command("confirm_entry").accepted
        assert self.goal("microscope", GOAL).accepted
        self.step(start)
        assert self.node.command("start").accepted
        self.step(start)
        assert self.task.state == "navigate"


def test_each_cycle_publishes_state_command_and_task():
    r = Rig()
    r.step()
    st, cmd = r.state_sub.latest(), r.cmd_sub.latest()
    assert st is not None and cmd is not None and r.task is not None
    np.testing.assert_allclose(st.tip_m, KIN.tip(np.zeros(5)))
    assert not st.estop and math.isnan(st.rcm_error_m)  # no sclera point yet
    np.testing.assert_array_equal(cmd.qd, np.zeros(5))
    assert r.task.state == "wait_entry" and "confirm entry" in r.task.waiting_for


def test_confirm_entry_records_the_sclera_point_the_settings_put_behind_the_tip():
    s = RobotSettings()
    r = Rig(replace(s, workflow=replace(s.workflow, entry_offset_m=0.01)))
    r.step()
    assert r.node.command("confirm_entry").accepted
    r.step()
    st = r.state_sub.latest()
    q = np.zeros(5)
    np.testing.assert_allclose(st.rcm_m, KIN.tip(q) - 0.01 * KIN.needle_direction(q), atol=1e-9)
    assert st.rcm_error_m < 1e-9
    assert r.task.state == "wait_microscope_goal"


def test_goal_queries_are_validated_and_answered():
    r = Rig()
    r.step(GOAL)
    reply = r.goal("microscope", GOAL)
    assert not reply.accepted and "sclera" in reply.message
    r.node.command("confirm_entry")
    assert not r.goal("microscope", [700.0, 10.0]).accepted  # outside the 640x480 image
    assert not r.goal("sideways", GOAL).accepted
    assert not r.goal("bscan", [128.0, 640.0]).accepted  # not before navigation
    reply = r.goal("microscope", GOAL)
    assert reply.accepted
    r.step(GOAL)
    np.testing.assert_allclose(r.task.microscope_goal_px, GOAL)
    assert r.task.waiting_for == "operator: start navigation"


def test_estop_holds_the_driver_at_once_latches_and_reset_returns_to_wait_entry():
    r = Rig()
    r.navigating()
    holds = r.driver.holds
    r.ui.publish(tp.ESTOP, m.EStop(engaged=True, reason="test"))
    assert r.driver.holds == holds + 1  # before the next control cycle
    np.testing.assert_array_equal(r.driver.qdot, np.zeros(5))
    r.step(GOAL)
    stop = r.stop_sub.recv(timeout=None)
    assert stop is not None and stop.code == "ESTOP" and stop.latched
    assert r.state_sub.latest().estop
    np.testing.assert_array_equal(r.cmd_sub.latest().qd, np.zeros(5))
    assert r.task.state == "estopped" and "reset the e-stop" in r.task.waiting_for
    assert not r.node.command("start").accepted
    r.ui.publish(tp.ESTOP, m.EStop(engaged=False))  # releasing the button alone does not clear it
    r.step(GOAL)
    assert r.task.state == "estopped"
    assert r.node.command("reset").accepted
    r.step(GOAL)
    assert r.task.state == "aborted"  # the sclera point was recorded: hold, then retract or new trial
    assert not r.state_sub.latest().estop


def test_stale_detections_hold_then_pause_navigation_on_the_receivers_clock():
    r = Rig()
    r.navigating()
    for _ in range(30):  # 0.6 s without a detection: a slow pipeline, so hold still and wait
        r.step(None)
    assert r.task.state == "navigate" and "holding for a fresh microscope detection" in r.task.message
    for _ in range(50):  # 1.6 s: back off along the needle and look again
        r.step(None)
    assert r.task.state == "navigate" and "backing off" in r.task.message
    for _ in range(210):  # nothing within recover_timeout_s (+ recover_retrace_s: it moved back): pause
        r.step(None)
    assert r.task.state == "paused" and "old" in r.task.message and "looked again" in r.task.message
    assert "resume" in r.task.waiting_for


def test_unknown_operator_action_is_reported():
    r = Rig()
    r.step()
    r.ui.publish(tp.OPERATOR, m.OperatorCommand(action="dance"))
    t = r.task_sub.latest()
    assert t is not None and "unknown command 'dance'" in t.message


@pytest.mark.parametrize(
    "hysteresis,phases",
    [
        (0.5, ["lower", "align", "align", "lower"]),  # realign until <= 0.5 px
        (0.0, ["lower", "align", "lower", "lower"]),  # the paper's single 1 px threshold
    ],
)
def test_realignment_hysteresis(hysteresis, phases):
    """The 1 px trigger stays; after it fires, alignment continues to 1 px - hysteresis."""
    s = RobotSettings()
    r = Rig(
        replace(
            s, workflow=replace(s.workflow, navigation=replace(s.workflow.navigation, realign_hysteresis_px=hysteresis))
        )
    )
    r.navigating()
    seen = []
    for err in (0.5, 1.2, 0.8, 0.4):  # pixel error of successive detections
        r.step(GOAL + [err, 0.0])
        seen.append(r.node.last_output.workflow.phase)
    assert seen == phases


# ---- the service shell -----------------------------------------------------------------------


def _service(**kw) -> tuple[RobotService, LocalBus, object]:
    hub = LocalHub()
    service = RobotService(LocalBus("robot", hub), RobotServiceSettings(**kw))
    ui = LocalBus("ui", hub)
    return service, ui, ui.subscribe(tp.TASK_STATE)


def test_service_starts_with_the_estop_latched_and_says_what_to_do():
    assert RobotServiceSettings().start_latched
    service, ui, task_sub = _service()
    try:
        out = service.node.control_step()
        assert out.stop is not None and out.stop.code.value == "ESTOP"
        np.testing.assert_array_equal(out.command.qdot, np.zeros(5))
        t = task_sub.latest()
        assert t.state == "estopped" and "restarted" in t.message
        assert "check the robot" in t.waiting_for and "reset the e-stop" in t.waiting_for
        assert "entry" not in t.waiting_for  # the UI would suggest 'confirm entry', which is refused now
        assert not service.node.command("confirm_entry").accepted
        assert service.node.command("reset").accepted  # the UI's reset button
        service.node.control_step()
        assert task_sub.latest().state == "wait_entry"
        # The twin starts with the needle 10 mm through the sclera: the sclera point is put there.
        assert service.node.command("confirm_entry").accepted
        service.node.control_step()
        p_rcm = service.node.loop.workflow.p_rcm
        np.testing.assert_allclose(p_rcm, service.driver.p_rcm, atol=5e-6)
    finally:
        service.close()


def test_service_can_start_unlatched():
    service, ui, task_sub = _service(start_latched=False)
    try:
        out = service.node.control_step()
        assert out.stop is None and task_sub.latest().state == "wait_entry"
    finally:
        service.close()
