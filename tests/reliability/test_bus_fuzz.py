"""Fuzzed bytes on the bus: counted as decode errors, never handed to a handler.

The same property through every receive path a service uses: ``Subscription._deliver`` with a
callback (operator commands, e-stop), queued subscriptions read with ``recv`` (detections,
B-scan perceptions), a ``ZenohBus`` subscription fed by a raw Zenoh publisher over loopback TCP,
and a ``ZenohBus`` queryable (the goal query) asked with garbage.
"""

from __future__ import annotations

import time

import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub, ZenohBus

from .fuzz import mutated_payload

HANDLED_TOPICS = [tp.ESTOP, tp.OPERATOR, tp.TOOL_DETECTION, tp.BSCAN_PERCEPTION, tp.GOAL, tp.ROBOT_COMMAND]


def _bad_payload(topic: tp.Topic) -> st.SearchStrategy[bytes]:
    """Bytes that are not a valid message of ``topic``'s type (filtered by the decoder itself)."""

    def invalid(b: bytes) -> bool:
        try:
            m.decode(b, topic.msg)
        except m.DecodeError:
            return True
        return False

    return (st.binary(max_size=256) | mutated_payload(topic.msg)).filter(invalid)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(data=st.data(), topic=st.sampled_from(HANDLED_TOPICS))
def test_local_subscription_counts_and_never_calls_the_handler(data, topic):
    bus = LocalBus("robot", LocalHub())
    seen: list[m.Message] = []
    sub = bus.subscribe(topic, seen.append)
    queued = bus.subscribe(topic, latest_only=False)
    payloads = data.draw(st.lists(_bad_payload(topic), min_size=1, max_size=5))
    for p in payloads:
        sub._deliver(p)
        queued._deliver(memoryview(p))
    assert seen == []
    assert sub.decode_errors == len(payloads) and queued.decode_errors == 0  # queued: decoded on recv
    assert queued.recv(timeout=0.01) is None and queued.latest() is None
    assert queued.decode_errors == len(payloads)
    assert bus.decode_errors == 2 * len(payloads)
    good = topic.msg()
    sub._deliver(m.encode(good))
    assert len(seen) == 1 and type(seen[0]) is topic.msg  # the subscription still works


def test_zenoh_subscription_skips_garbage_in_order(peer_factory):
    """Raw Zenoh puts of garbage on the operator key, then one valid command: only it arrives."""
    robot = ZenohBus(peer_factory(), "robot", alive=False)
    raw = peer_factory()
    seen: list[m.OperatorCommand] = []
    sub = robot.subscribe(tp.OPERATOR, seen.append)
    pub = raw.declare_publisher(robot.key(tp.OPERATOR), congestion_control=zenoh.CongestionControl.BLOCK)
    deadline = time.monotonic() + 10
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.02)
    env_bad = m.encode(m.OperatorCommand(action="start"))[:-3]
    garbage = [b"", b"\xc1", b"\x00" * 100, env_bad, m.encode(m.EStop()), m.encode(m.Goal())]
    for g in garbage:
        pub.put(g)
    pub.put(m.encode(m.OperatorCommand(action="pause", note="valid")))
    while not seen and time.monotonic() < deadline:
        time.sleep(0.02)
    assert [c.note for c in seen] == ["valid"]
    assert sub.decode_errors == len(garbage) and robot.decode_errors == len(garbage)
    robot.close()


def test_zenoh_goal_queryable_refuses_garbage(peer_factory):
    robot = ZenohBus(peer_factory(), "robot", alive=False)
    client = peer_factory()
    calls: list[m.Goal] = []

    def handler(goal: m.Goal) -> m.GoalReply:
        calls.append(goal)
        return m.GoalReply(accepted=True, message="ok")

    robot.queryable(tp.GOAL, handler)
    key = robot.key(tp.GOAL)
    gw = ZenohBus(client, "gateway", alive=False)
    deadline = time.monotonic() + 10
    reply = None
    while reply is None and time.monotonic() < deadline:  # wait for the queryable's route
        reply = gw.query(tp.GOAL, m.Goal(view="microscope"), m.GoalReply, timeout=1.0)
    assert reply is not None and reply.accepted and len(calls) == 1
    for payload in (b"\xc1\xc1", m.encode(m.EStop()), m.encode(m.Goal())[:-1]):
        replies = list(client.get(key, payload=payload, timeout=2.0))
        assert replies and all(r.ok is None and r.err is not None for r in replies)
    assert len(calls) == 1 and robot.decode_errors == 3
    robot.close()
    gw.close()
