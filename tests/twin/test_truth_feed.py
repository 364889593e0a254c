"""The twin's truth feed checks what it is fed: absurd, future, non-finite or out-of-order truths are
refused and counted, and the next good truth is taken (a bad one can no longer wedge the renderers)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared import topics as tp
from shared.bus import LocalBus, LocalHub
from shared.clock import SimClock
from shared.kinematics import RobotModel
from shared.twin.feed import MAX_FUTURE_S, SimTruthFeed, TruthTracker, truth_message, truth_problem
from shared.twin.tool import ToolTruth

MODEL = RobotModel()


def _truth(t: float, x: float = 0.0) -> ToolTruth:
    q = np.array([x, 0.0, 0.0, 0.0, 0.0])
    return ToolTruth(time=t, q=q.tolist(), tip=MODEL.tip(q).tolist(), direction=MODEL.needle_direction(q).tolist())


@pytest.fixture()
def setup():
    hub = LocalHub()
    clock = SimClock(100.0)
    robot, oct_bus = LocalBus("robot", hub, clock=clock), LocalBus("oct", hub, clock=clock)
    feed = SimTruthFeed(oct_bus, extrapolate=False)
    yield robot, feed, clock
    feed.close()


def test_a_truth_at_1e308_s_is_refused_and_the_feed_goes_on(setup):
    robot, feed, clock = setup
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(99.9)))
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(1e308, x=0.01)))
    assert feed.bad == 1 and feed.latest().time == pytest.approx(99.9)
    clock.advance(0.1)
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(100.0, x=0.002)))
    assert feed.latest().time == pytest.approx(100.0) and feed.truth(100.0).q[0] == pytest.approx(0.002)


def test_a_truth_from_the_future_is_refused_so_later_ones_still_count(setup):
    robot, feed, clock = setup
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(100.0 + MAX_FUTURE_S + 5.0, x=0.01)))  # 6 s ahead
    assert feed.bad == 1 and feed.latest() is None
    for k in range(1, 4):  # the needle keeps following the robot, not stuck at the future pose
        clock.advance(0.1)
        robot.publish(tp.SIM_TRUTH, truth_message(_truth(clock.now(), x=0.001 * k)))
        assert feed.truth(clock.now()).q[0] == pytest.approx(0.001 * k)
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(clock.now() + 0.5)))  # a little ahead: clock skew
    assert feed.bad == 1 and feed.latest().time == pytest.approx(clock.now() + 0.5)


@pytest.mark.parametrize(
    "bad",
    [
        {"time": math.nan},
        {"time": math.inf},
        {"time": -1.0},
        {"time": "soon"},
        {"time": True},
        {"q": [0.0, math.nan, 0.0, 0.0, 0.0]},
        {"q": [0.0] * 4},
        {"q": "00000"},
        {"tip": [0.0, 0.0, math.inf]},
        {"direction": [0.0, 0.0]},
        {"indentation": math.nan},
        {"depth_below_ilm": [1.0]},
        {"eye_offset": [0.0] * 4},
        {"contact_xy": [1e400, 0.0]},
        {"punctured": "yes"},
    ],
)
def test_non_finite_or_malformed_truths_are_refused(setup, bad):
    robot, feed, clock = setup
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(99.0)))
    msg = truth_message(_truth(99.5))
    msg.payload.update(bad)  # the payload is schema-free: the message itself is valid
    robot.publish(tp.SIM_TRUTH, msg)
    assert feed.bad == 1 and feed.latest().time == pytest.approx(99.0)


def test_out_of_order_truths_are_refused_and_counted(setup):
    robot, feed, clock = setup
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(99.0)))
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(98.0)))
    robot.publish(tp.SIM_TRUTH, truth_message(_truth(99.0)))  # the same time again is taken
    assert feed.bad == 1 and feed.tracker.received == 2 and "older" in feed.tracker.last_problem


def test_tracker_without_a_clock_keeps_the_absolute_bounds():
    tr = TruthTracker(MODEL)
    assert not tr.push(_truth(1e308)) and tr.refused == 1 and tr.latest() is None
    assert tr.push(_truth(1e9)) and tr.latest().time == 1e9  # far ahead, but nothing to compare with
    assert truth_problem(_truth(5.0), now=3.0) is not None and truth_problem(_truth(5.0), now=4.5) is None
