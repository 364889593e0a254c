"""WebSockets: JPEG frames (latest-only per client), the state channel, e-stop over WS, origins."""

from __future__ import annotations

import asyncio
import json

import pytest
from gw_support import jpeg_bytes, make_client, perception
from starlette.websockets import WebSocketDisconnect

from services.gateway.previews import ClientSlot, Frame, PreviewChannel
from shared import messages as m
from shared import topics as tp

WS = "ws://127.0.0.1:8000"  # the test client would otherwise say Host: testserver


def _jpeg(rig, topic, value):
    data = jpeg_bytes(value=value)
    view = "microscope" if topic is tp.CAMERA_PREVIEW else "bscan"
    bus = rig.camera if topic is tp.CAMERA_PREVIEW else rig.oct
    bus.publish(topic, m.JpegImage(view=view, jpeg=data, width=64, height=48))
    return data


@pytest.mark.parametrize("path, topic", [("/ws/microscope", tp.CAMERA_PREVIEW), ("/ws/bscan", tp.BSCAN_PREVIEW)])
def test_views_receive_the_jpeg_bytes(client, rig, path, topic):
    first = _jpeg(rig, topic, 10)
    with client.websocket_connect(WS + path) as ws:
        assert ws.receive_bytes() == first  # a new viewer gets the latest frame at once
        second = _jpeg(rig, topic, 200)
        assert ws.receive_bytes() == second
    assert client.app.state.core.previews["microscope" if "micro" in path else "bscan"].n_clients == 0


def test_frames_of_one_view_do_not_go_to_the_other(client, rig):
    with client.websocket_connect(WS + "/ws/bscan") as ws:
        _jpeg(rig, tp.CAMERA_PREVIEW, 10)
        b = _jpeg(rig, tp.BSCAN_PREVIEW, 90)
        assert ws.receive_bytes() == b


def test_state_channel_pushes_overlays(client, rig):
    rig.detection()
    rig.inference.publish(tp.BSCAN_PERCEPTION, perception())
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="waiting", waiting_for="microscope_goal"))
    with client.websocket_connect(WS + "/ws/state") as ws:
        s = json.loads(ws.receive_text())
        assert s["type"] == "state"
        assert s["tool"]["visible"] and s["perception"]["bscan_seq"] == 7
        assert s["task"]["waiting_for"] == "microscope_goal"
        rig.robot.publish(tp.TASK_STATE, m.TaskState(state="navigating"))
        for _ in range(50):
            s = json.loads(ws.receive_text())
            if s["type"] == "state" and s["task"]["state"] == "navigating":
                break
        assert s["task"]["state"] == "navigating"


def test_estop_over_the_state_channel(client, rig):
    with client.websocket_connect(WS + "/ws/state") as ws:
        ws.send_text(json.dumps({"type": "estop", "reason": "keyboard"}))
        for _ in range(100):
            reply = json.loads(ws.receive_text())
            if reply["type"] != "state":
                break
        assert reply == {"type": "ack", "action": "estop"}
    e = rig.estop.recv(0.5)
    assert e is not None and e.engaged and e.reason == "keyboard"


def test_state_channel_answers_garbage_with_an_error(client):
    with client.websocket_connect(WS + "/ws/state") as ws:
        ws.send_text("not json")
        for _ in range(100):
            reply = json.loads(ws.receive_text())
            if reply["type"] != "state":
                break
        assert reply["type"] == "error"


@pytest.mark.parametrize("path", ["/ws/state", "/ws/microscope", "/ws/bscan"])
def test_websockets_from_a_foreign_origin_are_refused(client, path):
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect(WS + path, headers={"origin": "http://evil.example"}) as ws:
            ws.receive_text()


def test_off_loopback_websockets_check_origin(hub, rig):
    with make_client(hub, host="0.0.0.0", operator_token="t") as c:
        with pytest.raises(WebSocketDisconnect):  # no Origin: not a browser of ours
            with c.websocket_connect(WS + "/ws/state") as ws:
                ws.receive_text()
        with c.websocket_connect(WS + "/ws/state", headers={"origin": "http://127.0.0.1:8000"}) as ws:
            assert json.loads(ws.receive_text())["auth_required"] is True
    with make_client(hub, host="0.0.0.0", operator_token="t", allowed_origins=["http://console.lab:9000"]) as c:
        with c.websocket_connect(WS + "/ws/state", headers={"origin": "http://console.lab:9000"}) as ws:
            assert json.loads(ws.receive_text())["type"] == "state"


# ---------------------------------------------------------------- latest-only slots


def _frame(i: int) -> Frame:
    return Frame(bytes([i]), i, 1, 1, float(i))


def test_a_slow_client_skips_frames_and_gets_the_newest():
    async def run() -> tuple[Frame, int, Frame]:
        loop = asyncio.get_running_loop()
        slow, fast = ClientSlot(loop), ClientSlot(loop)
        ch = PreviewChannel("microscope")
        ch.attach(slow)
        ch.attach(fast)
        got_fast = []
        for i in range(1, 11):
            ch.publish(_frame(i))
            got_fast.append(await fast.next())
        newest = await slow.next()
        return newest, slow.skipped, got_fast

    newest, skipped, got_fast = asyncio.run(run())
    assert newest.seq == 10 and skipped == 9
    assert [f.seq for f in got_fast] == list(range(1, 11))  # the other client missed nothing


def test_new_client_gets_latest_and_detach_stops_delivery():
    async def run():
        loop = asyncio.get_running_loop()
        ch = PreviewChannel("bscan")
        ch.publish(_frame(1))
        a = ClientSlot(loop)
        ch.attach(a)
        first = await a.next()
        ch.detach(a)
        ch.publish(_frame(2))
        return first, a.take(), ch.totals()

    first, after, totals = asyncio.run(run())
    assert first.seq == 1 and after is None and totals["clients"] == 0 and totals["received"] == 2


def test_offer_from_another_thread_wakes_the_sender():
    import threading

    async def run():
        loop = asyncio.get_running_loop()
        slot = ClientSlot(loop)
        threading.Timer(0.05, lambda: slot.offer(_frame(5))).start()
        return await asyncio.wait_for(slot.next(), 5.0)

    assert asyncio.run(run()).seq == 5
