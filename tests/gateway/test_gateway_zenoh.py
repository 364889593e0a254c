"""The gateway over real Zenoh: its own session from settings, service status and liveliness,
goal and command queries answered by a robot on another session, the e-stop delivered."""

from __future__ import annotations

import time

import numpy as np
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.settings import GatewaySettings
from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus


def _until(fn, timeout=8.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        v = fn()
        if v:
            return v
        time.sleep(0.1)
    return fn()


def test_gateway_over_zenoh(zenoh_router, peer_factory):
    settings = GatewaySettings(zenoh={"mode": "peer", "connect": [zenoh_router]}, status_period_s=0.3)
    robot_session = peer_factory()
    robot = ZenohBus(robot_session, "robot")
    robot.info["version"] = "robot-test"
    robot.start_status(0.3)
    goals: list[m.Goal] = []

    def on_goal(g: m.Goal) -> m.GoalReply:
        goals.append(g)
        return m.GoalReply(accepted=True, message="goal set")

    robot.queryable(tp.GOAL, on_goal)
    operator: list[m.OperatorCommand] = []

    def on_operator(c: m.OperatorCommand) -> m.GoalReply:
        operator.append(c)
        return m.GoalReply(accepted=c.action != "pause", message="nothing to pause" if c.action == "pause" else "ok")

    robot.queryable(tp.OPERATOR, on_operator)
    estop = robot.subscribe(tp.ESTOP)
    inference = ZenohBus(peer_factory(), "inference")
    app = create_app(settings)  # no bus injected: the lifespan opens the session from the settings
    with TestClient(app, base_url="http://127.0.0.1:8000") as c:
        assert isinstance(app.state.bus, ZenohBus)
        services = _until(
            lambda: (lambda s: s if s["robot"]["liveliness"] and s["robot"]["pid"] else None)(
                c.get("/api/status").json()["services"]
            )
        )
        assert services["robot"]["alive"] and services["robot"]["info"] == {"version": "robot-test"}
        assert services["inference"]["liveliness"] and services["gateway"]["alive"]
        assert not services["oct"]["alive"]

        pub = inference.publisher(tp.TOOL_DETECTION)
        assert pub.wait_for_subscribers(5.0)
        pub.put(m.ToolDetection(visible=True, image_width=640, image_height=480))
        assert _until(lambda: c.get("/api/state").json()["tool"])
        r = c.post("/api/goal", json={"view": "microscope", "px": [100.0, 50.0]})
        assert r.status_code == 200 and r.json()["accepted"], r.json()
        assert len(goals) == 1 and np.allclose(goals[0].px, [100.0, 50.0])

        r = c.post("/api/command/confirm_entry")
        assert r.status_code == 200 and r.json()["accepted"], r.json()
        assert [x.action for x in operator] == ["confirm_entry"]
        r = c.post("/api/command/pause")  # refused: the robot's reason comes back
        assert r.status_code == 409 and not r.json()["ok"] and "nothing to pause" in r.json()["message"]
        assert c.post("/api/estop", json={"reason": "zenoh test"}).status_code == 200
        e = estop.recv(5.0)
        assert e is not None and e.engaged and e.reason == "zenoh test"

        # The robot goes away: its liveliness token disappears and goals fail clearly.
        robot.close()
        robot_session.close()  # (closing the bus alone leaves its queryable declared)
        assert _until(lambda: not c.get("/api/status").json()["services"]["robot"]["liveliness"])
        r = c.post("/api/goal", json={"view": "microscope", "px": [100.0, 50.0]})
        assert r.status_code == 503 and "robot service not reachable" in r.json()["message"]
        r = c.post("/api/command/start")
        assert r.status_code == 503 and "not confirmed" in r.json()["message"]
        # The gateway publishes its own status, which the monitor lists.
        assert _until(lambda: "gateway" in c.get("/api/metrics").json()["services"])
    inference.close()
