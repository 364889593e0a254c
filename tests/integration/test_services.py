"""Real service processes on loopback Zenoh: messages flow, liveliness comes and goes, bad settings stop start-up."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from shared import topics as tp
from shared.bus import ZenohBus, alive_services

PY = sys.executable


def _spawn(name: str, env: dict[str, str], *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [PY, "-m", "eyesurg.cli", name, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _wait_alive(session, names: set[str], timeout: float) -> set[str]:
    deadline = time.time() + timeout
    alive: set[str] = set()
    while time.time() < deadline:
        alive = set(alive_services(session, timeout=0.5))
        if names <= alive:
            break
        time.sleep(0.2)
    return alive


@pytest.fixture()
def robot_and_oct(stack_env, tmp_path):
    env = dict(stack_env, EYESURG_CALIBRATION__PATH=str(tmp_path / "galvo.json"))
    procs = {n: _spawn(n, env) for n in ("robot", "oct")}
    yield procs, env
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs.values():
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()


def test_services_come_alive_publish_and_are_reported_dead_when_killed(robot_and_oct, peer_factory, zenoh_router):
    procs, env = robot_and_oct
    observer = peer_factory()
    alive = _wait_alive(observer, {"robot", "oct"}, 60)
    assert {"robot", "oct"} <= alive, {n: p.poll() for n, p in procs.items()}

    bus = ZenohBus(observer, "test", alive=False)
    states = bus.subscribe(tp.ROBOT_STATE)
    bscans = bus.subscribe(tp.BSCAN)
    st = states.recv(15.0)
    bs = bscans.recv(30.0)
    assert st is not None and st.header.source == "robot" and st.q.shape == (5,)
    assert bs is not None and bs.image.shape == (1024, 512)
    assert [s for s, _ in bs.header.stamps][-2:] == ["oct:bscan:pub", "test:bscan:recv"]

    out = subprocess.run(
        [PY, "-m", "eyesurg.cli", "status", "--json", "--seconds", "2", "--connect", zenoh_router],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    report = json.loads(out.stdout)
    assert {"robot", "oct"} <= set(report["alive"])
    assert report["status"]["oct"]["pub_hz"]["oct/bscan"] > 10
    assert report["status"]["robot"]["pub_hz"]["robot/state"] > 10

    procs["oct"].kill()
    procs["oct"].wait(10)
    deadline = time.time() + 30
    alive = set(alive_services(observer, timeout=2.0))
    while time.time() < deadline and not ("oct" not in alive and "robot" in alive):
        time.sleep(0.2)
        alive = set(alive_services(observer, timeout=2.0))  # a loaded machine can miss one liveliness reply
    assert "oct" not in alive and "robot" in alive, alive
    bus.close()


def test_invalid_settings_stop_startup_naming_the_field(stack_env, tmp_path):
    cfg = tmp_path / "robot.yaml"
    cfg.write_text("logic: {mpc: {rate_hz: -5}}\n")
    r = subprocess.run(
        [PY, "-m", "eyesurg.cli", "robot", "--config", str(cfg)],
        env=stack_env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "logic.mpc" in r.stderr and "rate_hz" in r.stderr


def test_host_settings_files_load_with_their_service_settings(monkeypatch):
    from pathlib import Path

    from services.gateway.settings import GatewaySettings
    from services.inference.service import InferenceSettings
    from services.oct.settings import OctSettings
    from services.robot.service import RobotServiceSettings
    from shared.settings import load_settings

    root = Path(__file__).resolve().parents[2] / "deploy" / "hosts"
    for name, cls in (
        ("robot", RobotServiceSettings),
        ("oct", OctSettings),
        ("inference", InferenceSettings),
        ("gateway", GatewaySettings),
    ):
        s = load_settings(cls, root / f"{name}.yaml")
        assert s.zenoh.mode == "client"
