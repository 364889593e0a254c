"""The robot node's e-stop does not wait for a control step, and operator commands sent as queries are
answered taken or refused, with the workflow's reason."""

from __future__ import annotations

import threading

import numpy as np
from test_robot_node import GOAL, Rig

from shared import messages as m
from shared import topics as tp


def _operator(r: Rig, action: str) -> m.GoalReply:
    reply = r.ui.query(tp.OPERATOR, m.OperatorCommand(action=action), m.GoalReply)
    assert reply is not None
    return reply


def test_operator_queries_are_answered_with_the_workflows_reason():
    r = Rig()
    r.step(GOAL)
    reply = _operator(r, "pause")
    assert not reply.accepted and reply.message == "nothing to pause in state 'wait_entry'"
    assert _operator(r, "confirm_entry").accepted
    r.step(GOAL)
    assert r.task.state == "wait_microscope_goal"
    reply = _operator(r, "dance")
    assert not reply.accepted and "unknown command 'dance'" in reply.message


def test_the_estop_puts_a_zero_command_on_the_bus_while_a_step_holds_the_loop():
    r = Rig()
    r.navigating()
    r.step(GOAL + 30.0)
    assert np.abs(r.cmd_sub.latest().qd).max() > 0  # moving
    done = threading.Event()
    with r.node.lock:  # a control step in its solve
        t = threading.Thread(target=lambda: (r.ui.publish(tp.ESTOP, m.EStop(reason="test")), done.set()))
        t.start()
        cmd = r.cmd_sub.recv(timeout=2.0)
        assert cmd is not None and not cmd.qd.any() and cmd.mode == "hold"
        assert r.driver.holds >= 1 and not r.driver.qdot.any()
        assert not done.is_set()  # latching it waits for the step; stopping did not
    t.join(2.0)
    assert done.is_set()
    r.step(GOAL + 30.0)
    assert r.task.state == "estopped" and not r.cmd_sub.latest().qd.any()


def test_a_step_computed_before_the_latch_sends_zero():
    r = Rig()
    r.navigating()
    node = r.node
    real_step = node.loop.step

    def step_then_estop(*args, **kw):
        out = real_step(*args, **kw)  # computed moving, before the e-stop
        threading.Thread(target=r.ui.publish, args=(tp.ESTOP, m.EStop(reason="late"))).start()
        threading.Event().wait(0.2)  # the e-stop halts meanwhile (its latch waits for this step)
        return out

    node.loop.step = step_then_estop
    r.clock.advance(0.02)
    out = node.control_step()
    node.loop.step = real_step
    assert np.abs(out.command.qdot).max() > 0  # the step wanted to move...
    assert not r.driver.qdot.any() and not r.cmd_sub.latest().qd.any()  # ...and was sent zero
