"""Payload limits of the bus: an oversized payload is counted as a decode error before it is decoded,
queued or handed to a handler, on the in-process bus and over Zenoh; valid messages at their bound pass."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from shared import bus as bus_mod
from shared import messages as m
from shared import topics as tp
from shared.bus import PAYLOAD_LIMITS, LocalBus, LocalHub, ZenohBus


def _huge_source(msg: m.Message, n: int = 50 * 1024 * 1024) -> bytes:
    env = msgpack.unpackb(m.encode(msg), raw=False)
    env["m"]["header"]["source"] = "x" * n
    return msgpack.packb(env, use_bin_type=True)


@pytest.fixture()
def decode_calls(monkeypatch):
    calls = []
    real = m.decode

    def spy(data, expected=None):
        calls.append(len(data))
        return real(data, expected)

    monkeypatch.setattr(bus_mod.m, "decode", spy)
    return calls


def test_every_topic_has_a_limit_from_its_largest_message():
    assert set(PAYLOAD_LIMITS) == {t.id for t in tp.ALL_TOPICS}
    for t in tp.ALL_TOPICS:
        assert PAYLOAD_LIMITS[t.id] == m.max_encoded_bytes(t.msg)
    mib = 1024 * 1024
    assert PAYLOAD_LIMITS[tp.CSCAN.id] >= 64 * mib and PAYLOAD_LIMITS[tp.BSCAN.id] >= 64 * mib
    for t in (tp.ESTOP, tp.OPERATOR, tp.GOAL, tp.VOLUME_REQUEST, tp.SUPERVISOR_STOP, tp.ROBOT_COMMAND):
        assert PAYLOAD_LIMITS[t.id] < 128 * 1024, t.id


def test_an_oversized_payload_never_reaches_the_decoder_or_the_handler(decode_calls):
    hub = LocalHub()
    robot = LocalBus("robot", hub)
    seen = []
    sub = robot.subscribe(tp.ESTOP, seen.append)
    queued = robot.subscribe(tp.ESTOP, latest_only=False)
    state = robot.subscribe(tp.ROBOT_STATE)
    data = _huge_source(m.EStop(reason="x"))
    for s in (sub, queued):
        s._deliver(data)
    state._deliver(_huge_source(m.RobotState(), 100_000))  # well over a state message's limit too
    assert decode_calls == [] and seen == [] and queued.recv(0.01) is None and state.recv(0.01) is None
    assert sub.decode_errors == queued.decode_errors == state.decode_errors == 1 and robot.decode_errors == 3
    assert sub.rate.count == 0 and len(queued.slot) == 0
    gw = LocalBus("gateway", hub)
    gw.publish(tp.ESTOP, m.EStop(reason="ok"))  # a valid one still goes through
    assert [e.reason for e in seen] == ["ok"] and queued.recv(0.1).reason == "ok"


def test_the_largest_valid_camera_frame_passes_the_bus():
    hub = LocalHub()
    cam, inf = LocalBus("camera", hub), LocalBus("inference", hub)
    sub = inf.subscribe(tp.CAMERA_FRAME)
    img = np.zeros((m.MAX_IMAGE_SIDE, m.MAX_IMAGE_SIDE, 3), np.uint8)
    img[-1, -1] = 7
    cam.publish(tp.CAMERA_FRAME, m.CameraFrame(image=img, header=m.Header(source="s" * m.MAX_ID_CHARS)))
    got = sub.recv(0.5)
    assert got is not None and got.image.shape == img.shape and got.image[-1, -1, 0] == 7
    assert sub.decode_errors == 0


def test_a_status_watch_counts_oversized_payloads():
    hub = LocalHub()
    gw = LocalBus("gateway", hub)
    w = bus_mod.Watch(gw, "service status")
    seen = []
    w._deliver(_huge_source(m.ServiceStatus(service="oct"), 2 * 1024 * 1024), m.ServiceStatus, seen.append)
    w._deliver(m.encode(m.ServiceStatus(service="oct")), m.ServiceStatus, seen.append)
    assert w.decode_errors == 1 and gw.decode_errors == 1 and [s.service for s in seen] == ["oct"]


def _wait_for(fn, timeout=5.0):
    deadline = time.time() + timeout
    while time.time() < deadline and not fn():
        time.sleep(0.05)
    return fn()


def test_zenoh_oversized_payloads_are_dropped_before_decoding(peer_factory):
    robot = ZenohBus(peer_factory(), "robot")
    seen = []
    sub = robot.subscribe(tp.ESTOP, seen.append)
    raw = peer_factory().declare_publisher(tp.ESTOP.key())
    assert _wait_for(lambda: raw.matching_status.matching)
    raw.put(_huge_source(m.EStop(reason="big"), 1024 * 1024))
    raw.put(m.encode(m.EStop(reason="small")))
    assert _wait_for(lambda: len(seen) == 1)
    assert [e.reason for e in seen] == ["small"] and sub.decode_errors == 1 and robot.decode_errors == 1
    robot.close()


def test_the_transport_drops_a_message_over_its_reassembly_limit(zenoh_port):
    """Below the per-topic limits, the transport itself refuses to reassemble a message over its cap: the
    receiver holds no buffer for it, and the next message still arrives."""
    import zenoh

    from shared.bus import TRANSPORT_MAX_MESSAGE, open_session, zenoh_config

    assert max(PAYLOAD_LIMITS.values()) < TRANSPORT_MAX_MESSAGE < 1 << 30  # Zenoh's default is 1 GiB
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    cap = 1 << 20
    rx = open_session(zenoh_config("peer", listen=[endpoint], shared_memory=False, max_message_bytes=cap))
    tx = open_session(zenoh_config("peer", connect=[endpoint], shared_memory=False))
    got: list[int] = []
    try:
        rx.declare_subscriber("limits/test", lambda s: got.append(len(s.payload.to_bytes())))
        pub = tx.declare_publisher("limits/test", congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.time() + 10
        while time.time() < deadline and not got:
            pub.put(b"hello")
            time.sleep(0.1)
        assert got, "the subscriber never matched"
        got.clear()
        pub.put(b"x" * (4 * cap))
        pub.put(b"after")
        deadline = time.time() + 10
        while time.time() < deadline and 5 not in got:
            time.sleep(0.05)
        assert got == [5]
    finally:
        tx.close()
        rx.close()


def test_a_flood_of_bad_messages_is_counted_in_full_but_logged_once_a_second(caplog, monkeypatch):
    bus = LocalBus("robot", LocalHub())
    sub = bus.subscribe(tp.ESTOP)
    monkeypatch.setattr(bus_mod, "_drop_log_state", {})
    with caplog.at_level("WARNING", logger="shared.bus"):
        for _ in range(500):
            sub._decode(b"\xc1 not msgpack", 0.0)
    assert sub.decode_errors == 500
    assert len([r for r in caplog.records if "dropped" in r.getMessage()]) == 1
    monkeypatch.setattr(bus_mod, "DROP_LOG_INTERVAL_S", 0.0)
    with caplog.at_level("WARNING", logger="shared.bus"):
        sub._decode(b"\xc1", 0.0)
    assert "499 more dropped" in caplog.records[-1].getMessage()
