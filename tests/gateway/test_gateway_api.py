"""HTTP API of the gateway on a LocalBus: status, commands, goals (every refusal), security."""

from __future__ import annotations

import time

import numpy as np
import pytest
from gw_support import jpeg_bytes, make_client, perception, until

from shared import messages as m
from shared import topics as tp


def test_pages_and_static_files_are_served(client):
    r = client.get("/")
    assert r.status_code == 200 and "E-STOP" in r.text and "/static/app.js" in r.text
    for path in ("/static/app.js", "/static/style.css", "/static/monitor.js"):
        assert client.get(path).status_code == 200
    assert "latency monitor" in client.get("/monitor").text
    # No CDN, no external fetches: every script and stylesheet is local.
    for page in ("/", "/monitor"):
        assert "https://" not in client.get(page).text


def test_status_reports_services_calibration_models_robot(client, rig):
    core = client.app.state.core
    core.on_status(m.ServiceStatus(service="oct", pid=42, pub_hz={"oct/bscan": 100.0}))
    rig.oct.publish(tp.CALIBRATION, m.Calibration(status="ok", rms_residual_px=0.8, n_points=25))
    rig.detection()
    rig.inference.publish(tp.BSCAN_PERCEPTION, perception())
    rig.robot.publish(
        tp.ROBOT_STATE,
        m.RobotState(q=np.array([0.001, 0.002, 0.003, 0.0, 0.1]), rcm_error_m=6e-6, operating_state="ENABLED"),
    )
    s = client.get("/api/status").json()
    assert s["services"]["oct"]["alive"] and s["services"]["oct"]["pid"] == 42
    assert not s["services"]["robot"]["alive"]
    assert s["calibration"]["status"] == "ok" and s["calibration"]["n_points"] == 25
    assert s["models"] == {"microscope": "micro-test-1", "bscan": "bscan-test-1"}
    assert s["robot"]["rcm_error_um"] == pytest.approx(6.0) and s["robot"]["q"][2] == pytest.approx(0.003)
    assert s["auth_required"] is False


def test_state_carries_overlays(client, rig):
    rig.detection()
    rig.bscan()
    rig.inference.publish(tp.BSCAN_PERCEPTION, perception())
    rig.robot.publish(
        tp.TASK_STATE,
        m.TaskState(
            state="navigating",
            waiting_for="",
            tip_to_ilm_m=85e-6,
            tip_to_goal_m=np.nan,
            microscope_goal_px=np.array([300.0, 200.0]),
        ),
    )
    rig.robot.publish(tp.SUPERVISOR_STOP, m.SupervisorStop(code="rcm", message="RCM error 60 µm", latched=True))
    s = until(lambda: (lambda j: j if j["scan"] else None)(client.get("/api/state").json()))
    assert s["views"]["microscope"]["width"] == 640 and s["views"]["bscan"]["height"] == 1024
    assert s["tool"]["tip"] == [320.0, 240.0]
    assert s["scan"]["x0"] == [0.0, 0.0] and len(s["perception"]["ilm"]) == 512
    assert s["task"]["tip_to_ilm_um"] == pytest.approx(85.0) and s["task"]["tip_to_goal_um"] is None
    assert s["task"]["microscope_goal"] == [300.0, 200.0] and s["task"]["bscan_goal"] is None
    assert s["stop"]["code"] == "rcm" and "RCM" in s["stop"]["message"]


def test_state_carries_the_tip_to_microscope_goal_distance(client, rig):
    rig.detection()  # tip at (320, 240)
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="navigate", microscope_goal_px=np.array([350.0, 280.0])))
    s = until(lambda: (lambda j: j if j["task"] and j["tool"] else None)(client.get("/api/state").json()))
    assert s["task"]["tip_to_microscope_goal_px"] == pytest.approx(50.0) and s["task"]["tip_to_goal_um"] is None
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="wait_microscope_goal"))  # no goal: no distance
    assert until(lambda: client.get("/api/state").json()["task"]["tip_to_microscope_goal_px"] is None)


def _current(client, want: bool, timeout: float = 1.0) -> bool:
    """Whether the state's stop comes to be current (``want``) or not within ``timeout`` (the state is cached for
    20 ms)."""
    return bool(until(lambda: client.get("/api/state").json()["stop"]["current"] is want, timeout=timeout))


def test_a_stop_is_current_until_the_workflow_or_the_robot_moves_on(client, rig):
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="navigate"))
    rig.robot.publish(tp.SUPERVISOR_STOP, m.SupervisorStop(code="estop", message="e-stop: operator", latched=True))
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="estopped"))
    assert _current(client, True)
    rig.robot.publish(tp.ROBOT_STATE, m.RobotState(operating_state="FAULT", estop=True))
    assert not _current(client, False, timeout=0.2)
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="aborted"))  # reset: the stop is history
    assert _current(client, False) and client.get("/api/state").json()["stop"]["code"] == "estop"
    rig.robot.publish(tp.SUPERVISOR_STOP, m.SupervisorStop(code="rcm", message="RCM error"))
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="paused"))
    assert _current(client, True)
    rig.robot.publish(tp.ROBOT_STATE, m.RobotState(operating_state="PAUSED"))
    assert not _current(client, False, timeout=0.2)
    rig.robot.publish(tp.ROBOT_STATE, m.RobotState(operating_state="ENABLED"))  # moving again, sent after the stop
    assert _current(client, False)


@pytest.mark.parametrize(
    "state, microscope, bscan",
    [
        ("wait_entry", False, False),
        ("wait_microscope_goal", True, False),
        ("navigate", True, False),
        ("paused", False, False),
        ("wait_bscan_goal", False, True),
        ("insert", False, False),
        ("estopped", False, False),
    ],
)
def test_click_hints_are_lit_only_where_the_robot_takes_a_click(client, rig, state, microscope, bscan):
    rig.inference.publish(tp.BSCAN_PERCEPTION, perception())
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state=state))
    clicks = until(lambda: (lambda j: j["clicks"] if j["task"] else None)(client.get("/api/state").json()))
    assert (clicks["microscope"]["accepts"], clicks["bscan"]["accepts"]) == (microscope, bscan)
    assert clicks["microscope"]["text"] and clicks["bscan"]["text"]


def test_no_bscan_hint_without_a_fresh_perception(client, rig):
    core = client.app.state.core
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="wait_bscan_goal"))
    assert client.get("/api/state").json()["clicks"]["bscan"] == {
        "accepts": False,
        "text": "no B-scan perception yet: a subretinal goal needs one",
    }
    rig.inference.publish(tp.BSCAN_PERCEPTION, perception())
    assert until(lambda: client.get("/api/state").json()["clicks"]["bscan"]["accepts"])
    t = core.cache.clock.now() + 5.0
    core.cache.clock = type("Later", (), {"now": lambda self: t})()
    hint = until(lambda: (lambda h: None if h["accepts"] else h)(client.get("/api/state").json()["clicks"]["bscan"]))
    assert not hint["accepts"] and hint["text"].endswith(" s old: wait for a fresh one")


def test_trials_and_events_in_the_state_are_bounded_for_the_ui(client, rig):
    metrics = {f"metric_{k:03d}": float(k) for k in range(m.MAX_ITEMS)}
    rig.trials.publish(tp.TRIAL_RECORD, m.TrialRecord(trial_id="big", failure="f" * 4000, metrics=metrics))
    s = client.get("/api/state").json()
    t = s["trials"][-1]
    assert len(t["metrics"]) == 24 and t["metrics_omitted"] == m.MAX_ITEMS - 24 and len(t["failure"]) == 300
    assert all(len(e["text"]) <= 300 for e in s["events"])


def test_trials_view(client, rig):
    rig.trials.publish(
        tp.TRIAL_RECORD, m.TrialRecord(trial_id="t1", eye="eye1", success=True, metrics={"insertion_error_m": 26e-6})
    )
    t = client.get("/api/trials").json()
    assert [x["trial_id"] for x in t["trials"]] == ["t1"] and t["trials"][0]["metrics"]["insertion_error_m"] == 26e-6


@pytest.mark.parametrize("action", m.OPERATOR_ACTIONS)
def test_operator_actions_reach_the_robot(client, rig, action):
    r = client.post(f"/api/command/{action}", json={"note": "n"})
    assert r.status_code == 200 and r.json()["ok"] and r.json()["accepted"]
    got = rig.operator.recv(0.5)
    assert got.action == action and got.note == "n"


def test_an_action_the_robot_refuses_says_so_and_why(client, rig):
    rig.operator.reply = m.GoalReply(accepted=False, message="nothing to pause in state 'wait_entry'")
    r = client.post("/api/command/pause")
    assert r.status_code == 409
    j = r.json()
    assert j["ok"] is False and j["accepted"] is False and j["code"] == "refused_by_robot"
    assert j["message"] == "pause refused by the robot: nothing to pause in state 'wait_entry'"
    events = client.get("/api/state").json()["events"]
    assert any("pause refused by the robot" in e["text"] and e["level"] == "warn" for e in events)


def test_an_action_without_a_robot_is_not_reported_as_done(hub):
    from gw_support import make_client

    with make_client(hub, goal_timeout_s=0.2) as c:  # nothing answers operator queries on this hub
        r = c.post("/api/command/start")
    assert r.status_code == 503 and not r.json()["ok"] and "not confirmed" in r.json()["message"]


def test_unknown_action_changes_nothing(client, rig):
    assert client.post("/api/command/launch").status_code == 404
    assert rig.operator.recv(0.05) is None


def test_estop_is_published(client, rig):
    r = client.post("/api/estop", json={"reason": "test"})
    assert r.status_code == 200
    e = rig.estop.recv(0.5)
    assert e.engaged and e.reason == "test"


@pytest.mark.parametrize(
    "body, reason",
    [
        (b"", "operator"),
        (b"{not json", "operator (request body not understood)"),
        (b'{"reason": 17}', "operator (request body not understood)"),
        (b'{"reason": "' + b"x" * 300 + b'"}', "operator (request body not understood)"),  # over 200 characters
    ],
)
def test_estop_stops_whatever_its_body_says(client, rig, body, reason):
    r = client.post("/api/estop", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 200
    e = rig.estop.recv(0.5)
    assert e is not None and e.engaged and e.reason == reason


# ---------------------------------------------------------------------------- goals


def _ready(rig, client):
    rig.serve_goals()
    rig.detection()
    p = perception()
    p.geometry.n_depth = 1000  # the B-scan size comes with the perception's geometry (no full B-scans taken)
    rig.inference.publish(tp.BSCAN_PERCEPTION, p)
    assert until(lambda: client.app.state.core.image_dims("bscan") == (512, 1000))


def test_microscope_goal_accepted_reaches_robot(client, rig):
    _ready(rig, client)
    r = client.post("/api/goal", json={"view": "microscope", "px": [300.5, 200.0]})
    assert r.status_code == 200 and r.json()["accepted"]
    assert len(rig.goal_replies) == 1
    g = rig.goal_replies[0]
    assert g.view == "microscope" and list(g.px) == [300.5, 200.0]


def test_bscan_goal_on_axis_between_layers_accepted(client, rig):
    _ready(rig, client)
    # Axis from base (100,150) through tip (200,250): the point (260, 310) is on it, ahead of the tip.
    r = client.post("/api/goal", json={"view": "bscan", "px": [260.0, 310.0], "bscan_seq": 7})
    assert r.status_code == 200, r.json()
    assert rig.goal_replies[0].view == "bscan" and rig.goal_replies[0].bscan_seq == 7


@pytest.mark.parametrize(
    "body, code",
    [
        ({"view": "microscope", "px": [640.0, 10.0]}, "outside_image"),
        ({"view": "microscope", "px": [-1.0, 10.0]}, "outside_image"),
        ({"view": "bscan", "px": [10.0, 1000.0]}, "outside_image"),
        ({"view": "bscan", "px": [600.0, 400.0]}, "outside_image"),
        ({"view": "bscan", "px": [240.0, 290.0]}, "above_ilm"),  # on the axis, but above the ILM (row 300)
        ({"view": "bscan", "px": [350.0, 510.0]}, "below_rpe"),
        ({"view": "bscan", "px": [445.0, 495.0]}, "near_rpe"),  # on the axis, 13 µm above the RPE (floor 18)
        ({"view": "bscan", "px": [400.0, 350.0]}, "off_axis"),
    ],
)
def test_every_rejected_goal_says_why_and_changes_nothing(client, rig, body, code):
    _ready(rig, client)
    r = client.post("/api/goal", json=body)
    assert r.status_code == 422
    j = r.json()
    assert j["accepted"] is False and j["code"] == code and j["message"]
    assert rig.goal_replies == []  # never reached the robot


def test_bscan_goal_without_layers_or_needle_is_refused(client, rig):
    rig.serve_goals()
    rig.bscan()
    assert until(lambda: client.app.state.core.image_dims("bscan") == (512, 1024))
    assert client.post("/api/goal", json={"view": "bscan", "px": [260.0, 310.0]}).json()["code"] == "no_perception"
    p = perception(visible=False)
    rig.inference.publish(tp.BSCAN_PERCEPTION, p)
    assert client.post("/api/goal", json={"view": "bscan", "px": [260.0, 310.0]}).json()["code"] == "no_tool"
    p = perception(bscan_seq=8)
    p.layer_valid = np.zeros(512, bool)
    rig.inference.publish(tp.BSCAN_PERCEPTION, p)
    assert client.post("/api/goal", json={"view": "bscan", "px": [260.0, 310.0]}).json()["code"] == "no_layers"
    assert rig.goal_replies == []


def test_goal_checked_against_the_bscan_the_operator_saw(client, rig):
    _ready(rig, client)  # seq 7: ILM at 300
    rig.inference.publish(tp.BSCAN_PERCEPTION, perception(ilm=320.0, bscan_seq=8))
    assert client.post("/api/goal", json={"view": "bscan", "px": [260.0, 310.0], "bscan_seq": 7}).status_code == 200
    r = client.post("/api/goal", json={"view": "bscan", "px": [260.0, 310.0], "bscan_seq": 8})
    assert r.json()["code"] == "above_ilm"


def test_goal_when_workflow_is_not_waiting_is_refused_by_robot(client, rig):
    _ready(rig, client)
    rig.reply = m.GoalReply(accepted=False, message="not waiting for a microscope goal (state: inserting)")
    r = client.post("/api/goal", json={"view": "microscope", "px": [100.0, 100.0]})
    assert r.status_code == 409
    j = r.json()
    assert j["accepted"] is False and j["code"] == "refused_by_robot" and "not waiting" in j["message"]


@pytest.mark.parametrize(
    "state, view, says",
    [
        ("paused", "bscan", "B-scan goals are taken only while the workflow waits for the subretinal goal"),
        ("navigate", "bscan", "state 'wait_bscan_goal'"),
        (
            "wait_bscan_goal",
            "microscope",
            "microscope goals are taken only while the workflow waits for the microscope",
        ),
        ("estopped", "bscan", "the e-stop is engaged"),
    ],
)
def test_a_goal_in_the_wrong_phase_says_which_phase_takes_it(client, rig, state, view, says):
    _ready(rig, client)
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state=state))
    assert until(lambda: client.app.state.core.cache.task_state() == state)
    px = [260.0, 600.0] if view == "bscan" else [100.0, 100.0]  # the B-scan point is below the RPE: phase first
    r = client.post("/api/goal", json={"view": view, "px": px})
    assert r.status_code == 409, r.json()
    j = r.json()
    assert j["code"] == "wrong_phase" and says in j["message"], j
    assert state == "estopped" or f"it is now '{state}'" in j["message"], j
    assert rig.goal_replies == []


def test_goal_in_its_phase_is_checked_and_sent(client, rig):
    _ready(rig, client)
    rig.robot.publish(tp.TASK_STATE, m.TaskState(state="wait_bscan_goal"))
    assert until(lambda: client.app.state.core.cache.task_state() == "wait_bscan_goal")
    assert client.post("/api/goal", json={"view": "bscan", "px": [260.0, 600.0]}).json()["code"] == "below_rpe"
    assert client.post("/api/goal", json={"view": "bscan", "px": [260.0, 310.0]}).status_code == 200


def test_goal_without_robot_is_a_clear_error(client, rig):
    rig.detection()
    r = client.post("/api/goal", json={"view": "microscope", "px": [100.0, 100.0]})
    assert r.status_code == 503 and r.json()["message"].startswith("robot service not reachable")


def test_goal_before_any_image_is_refused(client, rig):
    rig.serve_goals()
    r = client.post("/api/goal", json={"view": "microscope", "px": [1.0, 1.0]})
    assert r.status_code == 422 and r.json()["code"] == "outside_image"


def test_microscope_size_falls_back_to_preview(client, rig):
    rig.serve_goals()
    rig.camera.publish(tp.CAMERA_PREVIEW, m.JpegImage(view="microscope", jpeg=jpeg_bytes(), width=64, height=48))
    assert client.post("/api/goal", json={"view": "microscope", "px": [70.0, 1.0]}).json()["code"] == "outside_image"
    assert client.post("/api/goal", json={"view": "microscope", "px": [60.0, 1.0]}).status_code == 200


@pytest.mark.parametrize(
    "body",
    [
        {"view": "side", "px": [1, 2]},
        {"view": "microscope", "px": [1]},
        {"view": "microscope", "px": [1, 2, 3]},
        {"view": "microscope"},
    ],
)
def test_malformed_goals_are_refused(client, rig, body):
    rig.serve_goals()
    r = client.post("/api/goal", json=body)
    assert r.status_code == 422 and r.json()["accepted"] is False and r.json()["message"]
    assert rig.goal_replies == []


# ---------------------------------------------------------------------------- security


def test_loopback_needs_no_token_but_pins_the_host(hub, rig):
    with make_client(hub) as c:
        assert c.post("/api/command/start").status_code == 200
        # DNS rebinding: a foreign host name resolving to 127.0.0.1 is refused.
        assert c.get("/api/state", headers={"host": "evil.example:8000"}).status_code == 403
        # A page from another origin cannot command.
        assert c.post("/api/command/start", headers={"origin": "http://evil.example"}).status_code == 403
        assert c.post("/api/command/pause", headers={"origin": "http://127.0.0.1:8000"}).status_code == 200


def test_off_loopback_commands_need_the_token(hub, rig):
    rig.serve_goals()
    with make_client(hub, host="0.0.0.0", operator_token="s3cret") as c:
        rig.detection()
        assert c.app.state.settings.auth_required
        assert c.get("/api/state").status_code == 200  # viewers see
        for path, body in (
            ("/api/command/start", None),
            ("/api/command/reset", None),
            ("/api/goal", {"view": "microscope", "px": [10.0, 10.0]}),
        ):
            assert c.post(path, json=body).status_code == 401
            assert c.post(path, json=body, headers={"x-operator-token": "wrong"}).status_code == 401
        assert rig.operator.recv(0.05) is None and rig.goal_replies == []
        assert c.post("/api/command/start", headers={"x-operator-token": "s3cret"}).status_code == 200
        assert c.post("/api/command/reset", headers={"authorization": "Bearer s3cret"}).status_code == 200
        assert [rig.operator.recv(0.5).action for _ in range(2)] == ["start", "reset"]
        r = c.post("/api/goal", json={"view": "microscope", "px": [10.0, 10.0]}, headers={"x-operator-token": "s3cret"})
        assert r.status_code == 200
        # The e-stop never needs the token.
        assert c.post("/api/estop").status_code == 200
        assert rig.estop.recv(0.5).engaged


def test_off_loopback_without_a_token_one_is_generated(hub):
    from services.gateway.app import create_app
    from services.gateway.settings import GatewaySettings
    from shared.bus import LocalBus

    app = create_app(GatewaySettings(host="10.0.0.5"), bus=LocalBus("gateway", hub))
    assert app.state.token_generated and len(app.state.token) >= 16
    app2 = create_app(GatewaySettings(), bus=LocalBus("gateway", hub))
    assert app2.state.token is None and not app2.state.token_generated


def test_http_port_from_environment(monkeypatch):
    from services.gateway.settings import GatewaySettings
    from shared.settings import load_settings

    monkeypatch.setenv("EYESURG_HTTP_PORT", "8123")
    monkeypatch.setenv("EYESURG_OPERATOR_TOKEN", "abc")
    s = load_settings(GatewaySettings)
    assert s.http_port == 8123 and s.operator_token == "abc" and s.host == "127.0.0.1"


def test_metrics_endpoints(client, rig):
    # The gateway takes no full B-scans: the B-scan's stages reach it in the stamps its perception carries.
    p = perception()
    t0 = time.time()
    p.header.stamps = [("oct:acquired", t0 - 0.02), ("oct:bscan:pub", t0 - 0.018), ("inference:bscan:recv", t0 - 0.017)]
    rig.inference.publish(tp.BSCAN_PERCEPTION, p)
    stage = "oct:bscan:pub -> inference:bscan:recv"

    def sampled():
        t = client.get("/api/metrics").json()["topics"].get("inference/bscan")
        return t if t and any(s["stage"] == stage and s["n"] == 1 for s in t["stages"]) else None

    t = until(sampled)
    assert t["count"] == 1
    assert "oct/bscan" not in client.get("/api/metrics").json()["topics"]
    j = client.get("/api/metrics").json()
    assert j["topics"]["inference/bscan"]["count"] == 1
    assert [e["stage"] for e in j["chain"]] == ["acquired", "delivered", "processed", "used"]
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    assert f'eyesurg_stage_latency_seconds_count{{topic="inference/bscan",stage="{stage}"}} 1' in r.text
    assert "# TYPE eyesurg_e2e_latency_seconds summary" in r.text
