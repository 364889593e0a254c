"""The bus over real Zenoh sessions on loopback, and the in-process LocalBus."""

from __future__ import annotations

import time

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub, ZenohBus, alive_services


def test_local_bus_stamps_and_latest_only():
    hub = LocalHub()
    a, b = LocalBus("oct", hub), LocalBus("inference", hub)
    sub = b.subscribe(tp.BSCAN)
    for _ in range(5):
        a.publish(tp.BSCAN, m.BScan())
    got = sub.recv(0.1)
    assert got.header.seq == 5 and sub.drops == 4
    assert [s for s, _ in got.header.stamps] == ["oct:bscan:pub", "inference:bscan:recv"]
    assert sub.recv(0.01) is None


def test_local_bus_commands_are_fifo():
    hub = LocalHub()
    a, b = LocalBus("gateway", hub), LocalBus("robot", hub)
    sub = b.subscribe(tp.OPERATOR)
    for action in ("start", "pause", "resume"):
        a.publish(tp.OPERATOR, m.OperatorCommand(action=action))
    assert [sub.recv(0.1).action for _ in range(3)] == ["start", "pause", "resume"]


def test_bad_bytes_are_counted_and_skipped():
    hub = LocalHub()
    b = LocalBus("robot", hub)
    seen = []
    sub = b.subscribe(tp.ESTOP, seen.append)
    sub._deliver(b"\x00garbage")
    sub._deliver(m.encode(m.EStop(reason="x")))
    assert sub.decode_errors == 1 and b.decode_errors == 1 and [e.reason for e in seen] == ["x"]


def test_zenoh_bscans_flow_latest_only_over_tcp(peer_factory):
    a = ZenohBus(peer_factory(shared_memory=False), "oct")
    b = ZenohBus(peer_factory(shared_memory=False), "inference")
    sub = b.subscribe(tp.BSCAN)
    pub = a.publisher(tp.BSCAN)
    assert pub.wait_for_subscribers(5.0)
    img = np.arange(1024 * 512, dtype=np.uint32).astype(np.uint8).reshape(1024, 512)
    for _ in range(50):
        pub.put(m.BScan(image=img))
    deadline = time.time() + 5
    last = None
    while time.time() < deadline:
        got = sub.recv(0.5)
        if got is None:
            break
        last = got
    assert last is not None and last.header.seq == 50  # BLOCK: the last one always arrives
    assert np.array_equal(last.image, img)
    assert sub.rate.count == 50  # nothing lost in transport
    a.close()
    b.close()


def test_zenoh_query_and_liveliness(peer_factory):
    robot = ZenohBus(peer_factory(), "robot")
    gw = ZenohBus(peer_factory(), "gateway")
    robot.queryable(tp.GOAL, lambda g: m.GoalReply(accepted=g.view == "microscope", message="ok"))
    # Until the queryable's declaration has reached the gateway a query gets no reply.
    r = _wait_for(lambda: gw.query(tp.GOAL, m.Goal(view="microscope", px=np.array([1.0, 2.0])), m.GoalReply))
    assert r is not None and r.accepted
    observer = peer_factory()
    deadline = time.time() + 5
    while time.time() < deadline and alive_services(observer) != ["gateway", "robot"]:
        time.sleep(0.1)
    assert alive_services(observer) == ["gateway", "robot"]
    robot.close()
    deadline = time.time() + 5
    alive = alive_services(observer)
    while time.time() < deadline and alive != ["gateway"]:  # an empty answer is a missed reply, not a result
        time.sleep(0.1)
        alive = alive_services(observer)
    assert alive == ["gateway"]
    gw.close()


def _wait_for(fn, timeout=5.0):
    deadline = time.time() + timeout
    while time.time() < deadline and not fn():
        time.sleep(0.05)
    return fn()


def test_zenoh_status_and_liveliness_watches(peer_factory):
    robot = ZenohBus(peer_factory(), "robot")
    robot.info["version"] = "v1"
    gw = ZenohBus(peer_factory(), "gateway")
    statuses, tokens = [], []
    sw = gw.watch_status(statuses.append)
    lw = gw.watch_liveliness(lambda name, alive: tokens.append((name, alive)))
    failing = gw.watch_status(lambda st: 1 / 0)  # a bad handler is logged, the transport goes on
    assert _wait_for(lambda: {("robot", True), ("gateway", True)} <= set(tokens))  # tokens already there
    robot.start_status(0.1)
    assert _wait_for(lambda: any(s.service == "robot" and s.info == {"version": "v1"} for s in statuses))
    assert _wait_for(lambda: failing.count >= 1) and sw.decode_errors == 0

    raw = peer_factory().declare_publisher(tp.status_key("oct"))
    assert _wait_for(lambda: raw.matching_status.matching)
    raw.put(b"\x00garbage")
    assert _wait_for(lambda: sw.decode_errors == 1 and failing.decode_errors == 1)
    assert gw.decode_errors == 2 and gw.status().decode_errors == 2
    assert not any(s.service == "oct" for s in statuses)

    robot.close()
    assert _wait_for(lambda: ("robot", False) in tokens)
    sw.close()
    n, heard = len(statuses), failing.count
    raw.put(m.encode(m.ServiceStatus(service="oct")))
    assert _wait_for(lambda: failing.count > heard)  # delivered to the watch still open
    assert len(statuses) == n  # a closed watch hears nothing more
    assert lw in gw.watches
    gw.close()


def test_zenoh_liveliness_watch_without_history(peer_factory):
    robot = ZenohBus(peer_factory(), "robot")
    gw = ZenohBus(peer_factory(), "gateway", alive=False)
    assert _wait_for(lambda: alive_services(gw.session, timeout=0.5) == ["robot"])
    tokens = []
    gw.watch_liveliness(lambda name, alive: tokens.append((name, alive)), history=False)
    time.sleep(0.5)
    assert tokens == []  # the robot's token predates the watch: not reported
    inference = ZenohBus(peer_factory(), "inference")
    assert _wait_for(lambda: ("inference", True) in tokens)
    assert ("robot", True) not in tokens
    inference.close()
    assert _wait_for(lambda: ("inference", False) in tokens)
    robot.close()
    gw.close()


def test_local_bus_watches_are_silent_and_closed_with_the_bus():
    hub = LocalHub()
    gw, robot = LocalBus("gateway", hub), LocalBus("robot", hub)
    seen = []
    sw = gw.watch_status(seen.append)
    lw = gw.watch_liveliness(lambda name, alive: seen.append((name, alive)))
    robot.publish(tp.ROBOT_STATE, m.RobotState())
    assert seen == [] and gw.watches == [sw, lw]
    gw.close()
    sw.close()  # closing twice is harmless
    assert seen == []
