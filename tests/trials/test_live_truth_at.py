"""The live rig labels what a volume shows with the truth of when it was acquired (``LiveRig.truth_at``).

Real Zenoh sessions on loopback: a twin-side session publishes the simulated robot's truth stream, the
rig picks the one nearest in time to each asked-for instant.
"""

from __future__ import annotations

import time

import numpy as np

from eyesurg.runtime.live import LiveRig
from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus
from shared.twin.feed import truth_message
from shared.twin.rig import Rig


def test_truth_at_picks_the_truth_nearest_in_time(peer_factory):
    twin = ZenohBus(peer_factory(), "robot", alive=False)
    twin.subscribe(tp.OPERATOR, lambda _m: None)  # the rig waits for its operator commands' subscriber
    rig = LiveRig(peer_factory(), "eye1")
    try:
        pub = twin.publisher(tp.SIM_TRUTH)
        assert pub.wait_for_subscribers(10.0)
        base = Rig(eye="eye1").static_truth()
        assert rig.truth_at(1.0) is None
        for i, t in enumerate((10.00, 10.02, 10.04, 10.06)):
            truth = base.__class__.from_dict({**base.to_dict(), "time": t, "indentation": 1e-6 * i})
            pub.put(truth_message(truth))
        deadline = time.time() + 5.0
        while time.time() < deadline and (rig.truth() is None or rig.truth().time < 10.06):
            time.sleep(0.02)
        assert np.isclose(rig.truth_at(10.029).time, 10.02)
        assert np.isclose(rig.truth_at(10.031).time, 10.04)
        assert np.isclose(rig.truth_at(9.0).time, 10.00)
        assert np.isclose(rig.truth_at(11.0).time, 10.06)
        assert np.isclose(rig.truth_at(10.04).indentation, 2e-6)
    finally:
        rig.close()
        twin.close()


def test_a_truth_without_a_usable_time_is_not_kept_for_truth_at(peer_factory):
    twin = ZenohBus(peer_factory(), "robot", alive=False)
    twin.subscribe(tp.OPERATOR, lambda _m: None)
    rig = LiveRig(peer_factory(), "eye1")
    try:
        pub = twin.publisher(tp.SIM_TRUTH)
        assert pub.wait_for_subscribers(10.0)
        base = Rig(eye="eye1").static_truth()
        for t in (float("nan"), "soon", 10.0):
            pub.put(m.SimTruth(payload={**base.to_dict(), "time": t}))
        deadline = time.time() + 5.0
        while time.time() < deadline and (rig.truth() is None or rig.truth().time != 10.0):
            time.sleep(0.02)
        assert np.isclose(rig.truth_at(0.0).time, 10.0)  # the NaN and the string never entered the history
    finally:
        rig.close()
        twin.close()
