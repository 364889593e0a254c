"""Zenoh access control from deploy/zenoh/acl and deploy/zenoh/tls, enforced by a real router.

A router-mode session is opened on loopback with the deployment's router config (only the
listen endpoint, the credentials file and certificate paths are replaced by throwaway ones), and
clients are opened with the deployment's per-service client configs (user/password ones through
``eyesurg.access``, as ``eyesurg up`` makes them).  Both identity schemes are exercised:
user/password over TCP (``acl/``) and certificate common names over mutual TLS (``tls/``,
certificates made by ``gen-certs.sh`` with openssl).

Shown for each: a forbidden publisher's robot commands, operator commands and e-stops do not
arrive while the allowed ones do; only the gateway gets goal and operator-action replies; a rogue
goal answerer is never heard; sessions with wrong credentials or no certificate are refused.  Absence is judged
after a later message from the *same* session (same priority, so same order) has arrived.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh

from eyesurg import access
from eyesurg.launcher import free_port

ROOT = Path(__file__).resolve().parents[2]
ACL = access.ACL_DIR
TLS = ROOT / "deploy" / "zenoh" / "tls"
SERVICES = access.IDENTITIES
RIG = "eyesurg/rig0"
WAIT_S = 10.0


def _set(conf: Any, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


class Received:
    """Payloads received on one key, with a wait for a given one."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._cv = threading.Condition()

    def __call__(self, sample: Any) -> None:
        with self._cv:
            self.items.append(sample.payload.to_bytes())
            self._cv.notify_all()

    def wait_for(self, payload: bytes, timeout: float = WAIT_S) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: payload in self.items, timeout)


Factory = Callable[..., Any]


@pytest.fixture()
def usrpwd_net(tmp_path):
    """Router and client factory with user/password identities over TCP."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    pw = access.new_passwords()
    cred = tmp_path / "credentials.txt"
    cred.write_text(access.credentials_text(pw))
    opened: list[Any] = []
    zenoh.init_log_from_env_or("off")
    router = zenoh.open(access.router_config(endpoint, pw, cred))

    def client(name: str, password: str | None = None, fail_fast: bool = False) -> Any:
        c = access.client_config(name, endpoint, pw[name] if password is None else password)
        if fail_fast:
            _set(c, "connect/timeout_ms", 2000)
            _set(c, "connect/exit_on_failure", True)
        s = zenoh.open(c)
        opened.append(s)
        return s

    yield client
    for s in opened:
        s.close()
    router.close()


@pytest.fixture()
def tls_net(tmp_path):
    """Router and client factory with certificate identities over mutual TLS."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make throwaway certificates")
    certs = tmp_path / "certs"
    subprocess.run(
        ["bash", str(TLS / "gen-certs.sh"), str(certs)],
        check=True,
        capture_output=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin:/usr/local/bin", "ROUTER_HOSTS": "DNS:zenohd", "DAYS": "2"},
    )
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    rc = zenoh.Config.from_file(str(TLS / "router.json5"))
    _set(rc, "listen/endpoints", [endpoint])
    for key, f in (
        ("root_ca_certificate", "ca.pem"),
        ("listen_private_key", "router.key"),
        ("listen_certificate", "router.pem"),
        ("connect_private_key", "router.key"),
        ("connect_certificate", "router.pem"),
    ):
        _set(rc, f"transport/link/tls/{key}", str(certs / f))
    opened: list[Any] = []
    zenoh.init_log_from_env_or("off")
    router = zenoh.open(rc)

    def client(name: str, cert: str | None = None, fail_fast: bool = False) -> Any:
        c = zenoh.Config.from_file(str(TLS / f"{name}.json5"))
        _set(c, "connect/endpoints", [endpoint])
        _set(c, "transport/link/tls/root_ca_certificate", str(certs / "ca.pem"))
        ident = cert or name
        if ident == "none":  # no client certificate at all
            _set(c, "transport/link/tls/enable_mtls", False)
            _set(c, "transport/link/tls/connect_private_key", None)
            _set(c, "transport/link/tls/connect_certificate", None)
        else:
            _set(c, "transport/link/tls/connect_private_key", str(certs / f"{ident}.key"))
            _set(c, "transport/link/tls/connect_certificate", str(certs / f"{ident}.pem"))
        if fail_fast:
            _set(c, "connect/timeout_ms", 2000)
            _set(c, "connect/exit_on_failure", True)
        s = zenoh.open(c)
        opened.append(s)
        return s

    client.certs = certs  # type: ignore[attr-defined]
    yield client
    for s in opened:
        s.close()
    router.close()


@pytest.fixture(params=["usrpwd", "tls"])
def net(request):
    return request.getfixturevalue(f"{request.param}_net")


def _put_then_marker(session: Any, key: str, payload: bytes, marker_key: str, marker: bytes) -> None:
    """``payload`` on ``key`` followed by ``marker`` on ``marker_key`` from the same session."""
    session.put(key, payload)
    session.put(marker_key, marker)


def _wait_route(session: Any, key: str, probe: Received, payload: bytes = b"route?") -> None:
    """Put probes from an allowed publisher until the subscription's route exists."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        session.put(key, payload)
        if probe.wait_for(payload, 0.2):
            return
    raise AssertionError(f"no route to the subscriber of {key}")


def test_only_the_robot_publishes_robot_commands(net):
    robot, observer = net("robot"), net("observer")
    gateway, inference, oct_ = net("gateway"), net("inference"), net("oct")
    cmd, other = Received(), Received()
    observer.declare_subscriber(f"{RIG}/robot/command", cmd)
    observer.declare_subscriber(f"{RIG}/**", other)
    _wait_route(robot, f"{RIG}/robot/command", cmd)
    for name, s, own in (
        ("gateway", gateway, "gateway/operator"),
        ("inference", inference, "inference/tool"),
        ("oct", oct_, "oct/bscan"),
    ):
        _put_then_marker(
            s, f"{RIG}/robot/command", f"forbidden-{name}".encode(), f"{RIG}/{own}", f"marker-{name}".encode()
        )
        assert other.wait_for(f"marker-{name}".encode()), f"{name} cannot even publish on its own key"
    robot.put(f"{RIG}/robot/command", b"allowed-robot")
    assert cmd.wait_for(b"allowed-robot")
    assert not [p for p in cmd.items if p.startswith(b"forbidden")], cmd.items
    assert not [p for p in other.items if p.startswith(b"forbidden")]


def test_only_the_camera_publishes_camera_frames(net):
    camera, observer, oct_, inference = net("camera"), net("observer"), net("oct"), net("inference")
    frames, other = Received(), Received()
    observer.declare_subscriber(f"{RIG}/camera/frame", frames)
    observer.declare_subscriber(f"{RIG}/**", other)
    _wait_route(camera, f"{RIG}/camera/frame", frames)
    for name, s, own in (("oct", oct_, "oct/bscan"), ("inference", inference, "inference/tool")):
        _put_then_marker(
            s, f"{RIG}/camera/frame", f"forbidden-{name}".encode(), f"{RIG}/{own}", f"marker-{name}".encode()
        )
        assert other.wait_for(f"marker-{name}".encode()), f"{name} cannot even publish on its own key"
    camera.put(f"{RIG}/camera/frame", b"allowed-camera")
    assert frames.wait_for(b"allowed-camera")
    assert not [p for p in frames.items if p.startswith(b"forbidden")], frames.items


def test_only_the_gateway_sends_operator_commands_and_estops(net):
    robot, gateway, inference = net("robot"), net("gateway"), net("inference")
    op, estop, seen = Received(), Received(), Received()
    robot.declare_subscriber(f"{RIG}/gateway/operator", op)
    robot.declare_subscriber(f"{RIG}/gateway/estop", estop)
    robot.declare_subscriber(f"{RIG}/inference/**", seen)
    _wait_route(gateway, f"{RIG}/gateway/operator", op)
    _wait_route(inference, f"{RIG}/inference/tool", seen)  # declared last, so the others are routed too
    _put_then_marker(inference, f"{RIG}/gateway/operator", b"forbidden-start", f"{RIG}/inference/tool", b"m1")
    _put_then_marker(inference, f"{RIG}/gateway/estop", b"forbidden-estop", f"{RIG}/inference/tool", b"m2")
    assert seen.wait_for(b"m2")
    gateway.put(f"{RIG}/gateway/estop", b"allowed-estop")
    assert estop.wait_for(b"allowed-estop")
    assert b"forbidden-start" not in op.items and estop.items == [b"allowed-estop"]


def _replies(session: Any, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=2.0) if r.ok is not None]


@pytest.mark.parametrize("name", ["goal", "operator"])
def test_only_the_gateway_gets_goal_and_operator_replies(net, name):
    """Goals and workflow actions are queries the robot answers; only the gateway's are answered."""
    robot, gateway, inference, observer = net("robot"), net("gateway"), net("inference"), net("observer")
    asked: list[str] = []
    key = f"{RIG}/gateway/{name}"

    def answer(query: Any) -> None:
        asked.append("q")
        query.reply(key, b"accepted")

    robot.declare_queryable(key, answer)
    deadline = time.monotonic() + WAIT_S
    while not _replies(gateway, key) and time.monotonic() < deadline:
        pass
    n_gateway = len(asked)
    assert n_gateway >= 1, "the gateway never reached the robot's goal queryable"
    assert _replies(inference, key) == [] and _replies(observer, key) == []
    assert len(asked) == n_gateway, "a forbidden querier's goal reached the robot"


def test_a_rogue_goal_answerer_is_never_heard(net):
    gateway, inference = net("gateway"), net("inference")
    key = f"{RIG}/gateway/goal"
    inference.declare_queryable(key, lambda q: q.reply(key, b"rogue-accepted"))
    time.sleep(0.5)  # give the (refused) declaration time to arrive
    assert _replies(gateway, key) == []


def test_wrong_credentials_are_refused(usrpwd_net):
    with pytest.raises(zenoh.ZError):
        usrpwd_net("robot", password="not-the-password", fail_fast=True)


def test_foreign_or_missing_certificates_are_refused(tls_net, tmp_path):
    with pytest.raises(zenoh.ZError):
        tls_net("robot", cert="none", fail_fast=True)
    # A certificate named "robot" from another CA.
    other = tmp_path / "other"
    subprocess.run(
        ["bash", str(TLS / "gen-certs.sh"), str(other)],
        check=True,
        capture_output=True,
        timeout=120,
        env={"PATH": "/usr/bin:/bin:/usr/local/bin", "NAMES": "robot", "DAYS": "2"},
    )
    shutil.copy(other / "robot.key", tls_net.certs / "foreign.key")
    shutil.copy(other / "robot.pem", tls_net.certs / "foreign.pem")
    with pytest.raises(zenoh.ZError):
        tls_net("robot", cert="foreign", fail_fast=True)


def _strip_comments(text: str) -> str:
    return re.sub(r"^\s*//.*$", "", text, flags=re.M)


def test_tls_and_usrpwd_routers_enforce_the_same_rules():
    a = json.loads(zenoh.Config.from_file(str(ACL / "router.json5")).get_json("access_control"))
    b = json.loads(zenoh.Config.from_file(str(TLS / "router.json5")).get_json("access_control"))
    assert a["rules"] == b["rules"] and a["policies"] == b["policies"]
    assert a["default_permission"] == b["default_permission"] == "deny" and a["enabled"] and b["enabled"]
    assert sorted(s["id"] for s in a["subjects"]) == sorted(s["id"] for s in b["subjects"]) == sorted(SERVICES)
    for sa, sb in zip(a["subjects"], b["subjects"]):
        assert sa["usernames"] == sb["cert_common_names"] == [sa["id"]]
    for d in (ACL, TLS):
        for name in SERVICES:
            c = zenoh.Config.from_file(str(d / f"{name}.json5"))
            assert json.loads(c.get_json("mode")) == "client"
    assert "CHANGE-ME" in _strip_comments((ACL / "robot.json5").read_text())  # no real secret is shipped


def test_the_services_buses_work_under_the_acl(usrpwd_net):
    """What the services do (typed publishers, matching, liveliness, goal queries) is all allowed."""
    from shared import messages as m
    from shared import topics as tp
    from shared.bus import ZenohBus, alive_services

    robot = ZenohBus(usrpwd_net("robot"), "robot")
    gateway = ZenohBus(usrpwd_net("gateway"), "gateway")
    impostor = ZenohBus(usrpwd_net("inference"), "gateway", alive=False)  # claims to be the gateway
    observer = usrpwd_net("observer")
    states = gateway.subscribe(tp.ROBOT_STATE)
    estops: list[m.EStop] = []
    robot.subscribe(tp.ESTOP, estops.append)
    marker = Received()
    robot.session.declare_subscriber(f"{RIG}/inference/marker", marker)
    robot.queryable(tp.GOAL, lambda g: m.GoalReply(accepted=True, message=f"goal {g.view}"))
    pub = robot.publisher(tp.ROBOT_STATE)
    assert pub.wait_for_subscribers(WAIT_S)
    pub.put(m.RobotState(mode="hold"))
    got = states.recv(WAIT_S)
    assert got is not None and got.mode == "hold"
    reply = None
    deadline = time.monotonic() + WAIT_S
    while reply is None and time.monotonic() < deadline:
        reply = gateway.query(tp.GOAL, m.Goal(view="microscope"), m.GoalReply, timeout=1.0)
    assert reply is not None and reply.accepted
    assert impostor.query(tp.GOAL, m.Goal(view="microscope"), m.GoalReply, timeout=1.0) is None
    impostor.publish(tp.ESTOP, m.EStop(reason="impostor"))
    # Same priority and congestion control as the e-stop, so it cannot overtake it.
    impostor.session.put(
        f"{RIG}/inference/marker",
        b"after-estop",
        priority=zenoh.Priority.REAL_TIME,
        congestion_control=zenoh.CongestionControl.BLOCK,
        express=True,
    )
    gateway.publish(tp.ESTOP, m.EStop(reason="gateway"))
    assert marker.wait_for(b"after-estop")
    deadline = time.monotonic() + WAIT_S
    while not estops and time.monotonic() < deadline:
        time.sleep(0.02)
    assert [e.reason for e in estops] == ["gateway"]
    assert {"robot", "gateway"} <= set(alive_services(observer))
    for b in (robot, gateway, impostor):
        b.close()
