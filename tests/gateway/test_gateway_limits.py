"""The gateway's bounds: what it keeps from the bus and what it answers stay bounded under floods of
valid messages at their limits; oversized request bodies get 413 before parsing; commands check the
token before the body (401, not 422), while the e-stop needs no token but is size-limited too."""

from __future__ import annotations

import asyncio
import json

import msgpack
import pydantic
import pytest
from gw_support import make_client

from services.gateway.latency import MAX_OTHER_SERVICES, MAX_SOURCES_PER_TOPIC, MAX_STAGES_PER_TOPIC
from services.gateway.limits import MAX_BODY_BYTES, BodySizeLimit
from services.gateway.settings import GatewaySettings
from shared import messages as m
from shared import topics as tp

READ_PATHS = ("/api/state", "/api/status", "/api/trials", "/api/metrics", "/metrics")


def _name(prefix: str, i: int) -> str:
    return f"{prefix}-{i:05d}".ljust(m.MAX_ID_CHARS, "z")


def test_a_50_mb_header_source_is_not_kept(client, hub):
    env = msgpack.unpackb(m.encode(m.RobotState()), raw=False)
    env["m"]["header"]["source"] = "x" * (50 * 1024 * 1024)
    data = msgpack.packb(env, use_bin_type=True)
    for sub in list(hub.subs[tp.ROBOT_STATE.key()]):  # as the transport hands it over
        sub._deliver(data)
    core = client.app.state.core
    assert core.bus.decode_errors == 1 and core.cache.robot is None
    for path in READ_PATHS:
        assert len(client.get(path).content) < 64 * 1024, path


def _flood(core, rig, round_: int, n: int) -> None:
    info = {_name(f"i{k}", 0)[: m.MAX_ID_CHARS]: "v" * m.MAX_ID_CHARS for k in range(m.MAX_INFO_ITEMS)}
    rates = {_name(f"t{k}", 0): 1.0 for k in range(m.MAX_ITEMS)}
    for i in range(n):
        name = _name(f"svc{round_}", i)
        core.on_status(m.ServiceStatus(service=name, info=info, pub_hz=rates, sub_hz=rates, drops={"oct/bscan": 1}))
        core.cache.on_liveliness(name, True)
        stamps = [(_name(f"s{round_}-{i}-{k}", 0), 1.0 + k * 1e-3) for k in range(m.MAX_STAMPS)]
        rig.robot.publish(tp.ROBOT_STATE, m.RobotState(header=m.Header(source=_name(f"src{round_}", i), stamps=stamps)))
        rig.trials.publish(
            tp.TRIAL_RECORD,
            m.TrialRecord(
                trial_id=_name(f"trial{round_}", i),
                failure="f" * m.MAX_TEXT_CHARS,
                metrics={_name(f"m{k}", 0): float(k) for k in range(m.MAX_ITEMS)},
            ),
        )


def test_floods_of_valid_messages_at_their_bounds_keep_the_gateway_bounded(hub, rig):
    with make_client(hub, max_trials=20) as client:
        core = client.app.state.core
        sizes = []
        for round_ in range(2):
            _flood(core, rig, round_, 40)
            sizes.append({p: len(client.get(p).content) for p in READ_PATHS})
        cache, mon = core.cache, core.monitor
        assert len(cache.status) <= len(tp.COMPONENTS) + MAX_OTHER_SERVICES
        assert len(cache.alive) <= len(tp.COMPONENTS) + MAX_OTHER_SERVICES
        assert len(mon._status) <= len(tp.COMPONENTS) + MAX_OTHER_SERVICES
        robot = mon._topics[tp.ROBOT_STATE.id]
        assert len(robot.sources) == MAX_SOURCES_PER_TOPIC and len(robot.stages) == MAX_STAGES_PER_TOPIC
        assert len(cache.trials) == 20 and len(cache.events) <= 100
        topics = client.get("/api/metrics").json()["topics"]
        assert set(topics) <= set(tp.BY_ID)  # the floods' made-up topic ids are not reported
        for p in READ_PATHS:  # twice the flood, no bigger answers: bounded, not just small
            assert sizes[1][p] <= 1.05 * sizes[0][p] + 1024, (p, sizes)
            assert sizes[1][p] < 8 * 1024 * 1024, (p, sizes)


def test_stale_unknown_services_make_room_for_new_ones(client):
    core = client.app.state.core
    for i in range(MAX_OTHER_SERVICES + 3):
        core.on_status(m.ServiceStatus(service=f"extra{i}"))
    assert {f"extra{i}" for i in range(MAX_OTHER_SERVICES)} <= set(core.cache.status)
    assert "extra10" not in core.cache.status
    core.on_status(m.ServiceStatus(service="oct"))  # the rig's own services always have a place
    assert "oct" in core.cache.status
    core.cache.clock = type("Later", (), {"now": lambda self: 1e12})()  # every extra one is silent now
    core.on_status(m.ServiceStatus(service="newcomer"))
    assert "newcomer" in core.cache.status and len(core.cache.status) == MAX_OTHER_SERVICES + 1


def test_max_trials_is_bounded():
    with pytest.raises(pydantic.ValidationError):
        GatewaySettings(max_trials=10**6)


# ---------------------------------------------------------------------------- request bodies


def test_oversized_bodies_get_413_before_parsing_even_on_the_estop(client, rig):
    big = b'{"reason": "' + b"x" * (50 * 1024 * 1024) + b'"}'
    r = client.post("/api/estop", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["code"] == "too_large"
    assert client.post("/api/goal", content=big, headers={"content-type": "application/json"}).status_code == 413

    def chunks():  # no Content-Length: counted as it streams
        for _ in range(4):
            yield b"x" * (MAX_BODY_BYTES // 2)

    assert client.post("/api/estop", content=chunks(), headers={"content-type": "application/json"}).status_code == 413
    assert rig.estop.recv(0.05) is None
    ok = json.dumps({"reason": "r" * 200}).encode()
    assert client.post("/api/estop", content=ok, headers={"content-type": "application/json"}).status_code == 200
    assert rig.estop.recv(0.5).reason == "r" * 200


def _asgi(messages):
    """Run ``middleware`` on one HTTP request made of ``messages``; (inner app's bodies, responses sent)."""
    got, sent = [], []

    async def app(scope, receive, send):
        got.append((await receive())["body"])
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    async def run():
        queue = list(messages)

        async def receive():
            return queue.pop(0)

        async def send(msg):
            sent.append(msg)

        scope = {"type": "http", "method": "POST", "path": "/", "headers": []}
        await BodySizeLimit(app, max_bytes=100)(scope, receive, send)

    asyncio.run(run())
    return got, sent


def test_the_body_limit_counts_streamed_bytes():
    def part(body, more):
        return {"type": "http.request", "body": body, "more_body": more}

    got, sent = _asgi([part(b"a" * 60, True), part(b"b" * 60, False)])
    assert got == [] and sent[0]["status"] == 413  # the app never ran
    got, sent = _asgi([part(b"a" * 60, True), part(b"b" * 40, False)])
    assert got == [b"a" * 60 + b"b" * 40] and sent[0]["status"] == 200


# ---------------------------------------------------------------------------- token before body


def test_commands_check_the_token_before_the_body(hub, rig):
    rig.serve_goals()
    with make_client(hub, host="0.0.0.0", operator_token="s3cret") as c:
        bad_bodies = (b"{not json", b'{"view": "side"}', b'{"view": "microscope", "px": "x"}', b"[]")
        for path in ("/api/goal", "/api/command/start"):
            for body in bad_bodies:
                r = c.post(path, content=body, headers={"content-type": "application/json"})
                assert r.status_code == 401, (path, body, r.status_code)
        token = {"x-operator-token": "s3cret", "content-type": "application/json"}
        for body in bad_bodies:
            assert c.post("/api/goal", content=body, headers=token).status_code == 422
        assert (
            c.post(
                "/api/goal",
                content=b'{"view": "microscope"}',
                headers={"content-type": "application/json", "origin": "http://evil.example"},
            ).status_code
            == 403
        )
        assert rig.goal_replies == [] and rig.operator.recv(0.05) is None
        assert c.post("/api/estop", json={"reason": "no token needed"}).status_code == 200
        assert rig.estop.recv(0.5).reason == "no token needed"


def test_openapi_still_documents_the_command_bodies(client):
    paths = client.get("/openapi.json").json()["paths"]
    assert "requestBody" in paths["/api/goal"]["post"] and "requestBody" in paths["/api/estop"]["post"]
