"""MCAP recording and replay over real Zenoh."""

from __future__ import annotations

import threading
import time

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus
from shared.recording import Recorder, read_recording, record_session, replay, summary


def test_recorder_round_trip(tmp_path):
    path = tmp_path / "r.mcap"
    rec = Recorder(path, {"trial": "t1"})
    msg = m.ToolDetection(tip_px=np.array([3.0, 4.0]))
    msg.header.capture_time = 10.0
    rec.write(tp.TOOL_DETECTION.key(), m.encode(msg), 10.5, 10.0)
    rec.write(tp.ESTOP.key(), m.encode(m.EStop(reason="test")), 11.0)
    rec.close()
    rec.write(tp.ESTOP.key(), m.encode(m.EStop(reason="in flight at the stop")), 12.0)  # dropped, no error
    items = list(read_recording(path))
    assert [i.key for i in items] == [tp.TOOL_DETECTION.key(), tp.ESTOP.key()]
    assert np.allclose(items[0].decode().tip_px, [3, 4]) and items[0].log_time_s == 10.5
    assert summary(path)["metadata"] == {"trial": "t1"}


def _until(cond, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    return bool(cond())


def test_record_live_topics_then_replay_them(tmp_path, peer_factory, monkeypatch):
    path = tmp_path / "live.mcap"
    written: list[str] = []  # the keys the recorder has written, to know when the commands are in
    write = Recorder.write

    def counted_write(self, key, *args, **kwargs):
        write(self, key, *args, **kwargs)
        written.append(key)

    monkeypatch.setattr(Recorder, "write", counted_write)
    rec_session = peer_factory()
    stop = threading.Event()
    t = threading.Thread(target=record_session, args=(rec_session, path, "eyesurg", "rig0", stop))
    t.start()
    pub_bus = ZenohBus(peer_factory(), "gateway")
    pub = pub_bus.publisher(tp.OPERATOR)
    assert pub.wait_for_subscribers(5)
    for action in ("start", "pause", "resume"):
        pub.put(m.OperatorCommand(action=action))
    assert _until(lambda: written.count(tp.OPERATOR.key()) >= 3)
    stop.set()
    t.join(5)
    got = [r.decode().action for r in read_recording(path) if r.key == tp.OPERATOR.key()]
    assert got == ["start", "pause", "resume"]

    listener = ZenohBus(peer_factory(), "robot")
    sub = listener.subscribe(tp.OPERATOR)
    assert replay(peer_factory(), path, speed=0, match_wait_s=5.0) >= 3  # each publisher waits for the listener
    assert [sub.recv(2).action for _ in range(3)] == ["start", "pause", "resume"]


def test_a_recording_without_images_leaves_out_only_the_image_topics(tmp_path, peer_factory):
    from shared.recording import IMAGE_TOPICS, recording

    path = tmp_path / "no-images.mcap"
    bus = ZenohBus(peer_factory(), "gateway")
    ops, previews = bus.publisher(tp.OPERATOR), ZenohBus(peer_factory(), "camera").publisher(tp.CAMERA_PREVIEW)
    with recording(peer_factory(), path, IMAGE_TOPICS):
        assert ops.wait_for_subscribers(5) and previews.wait_for_subscribers(5)
        previews.put(m.JpegImage(jpeg=b"\xff\xd8 not much of an image"))
        ops.put(m.OperatorCommand(action="start"))
        time.sleep(1.0)
    assert [r.key for r in read_recording(path)] == [tp.OPERATOR.key()]
