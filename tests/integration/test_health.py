"""``eyesurg health``: healthy only while the service is alive and doing its job, on a real bus.

A real router and robot service run as processes on a free loopback port; the check is run as
the container healthchecks run it (``eyesurg health NAME`` with the service's environment).  It
passes while the robot publishes its state, fails once the robot is gone, and fails fast when
there is no router at all.  The judging rules (rates, calibration, weights, fed-but-silent
inference) are checked on status messages directly.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eyesurg.health import EXPECT, judge
from eyesurg.launcher import free_port
from shared import messages as m

ROOT = Path(__file__).resolve().parents[2]
READY_S = 90.0  # a loaded 2-core machine takes a while to import and start a service


def _status(service: str, pub: dict[str, float] | None = None, sub: dict[str, float] | None = None, **info: str):
    return m.ServiceStatus(service=service, pid=1, started_unix=0.0, pub_hz=pub or {}, sub_hz=sub or {}, info=info)


def test_judge_rates_calibration_weights_and_silent_inference():
    robot, oct_, inf = EXPECT["robot"], EXPECT["oct"], EXPECT["inference"]
    assert judge(robot, []) == "no status heard"
    assert judge(robot, [_status("robot", {"robot/state": 49.5})]) is None
    assert "below" in (judge(robot, [_status("robot", {"robot/state": 2.0})]) or "")
    # The best rate in the window counts: one status at a window boundary does not fail the check.
    assert judge(robot, [_status("robot", {"robot/state": 0.0}), _status("robot", {"robot/state": 40.0})]) is None
    assert judge(robot, [_status("robot", {"robot/state": 2.0})], min_hz=1.0) is None
    assert judge(oct_, [_status("oct", {"oct/bscan": 20.0}, calibration="ok")]) is None
    assert "calibration" in (judge(oct_, [_status("oct", {"oct/bscan": 20.0}, calibration="missing")]) or "")
    loaded = {"backend": "fp32-graph", "networks": "student"}
    assert "backend" in (judge(inf, [_status("inference")]) or "")
    assert judge(inf, [_status("inference", **loaded)]) is None  # nothing to do yet: healthy
    fed = _status("inference", {"inference/tool": 0.0}, {"camera/frame": 12.0}, **loaded)
    assert "publishes none" in (judge(inf, [fed]) or "")
    working = _status("inference", {"inference/tool": 1.5}, {"camera/frame": 12.0}, **loaded)
    assert judge(inf, [working]) is None


def _env(port: int) -> dict[str, str]:
    return dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        OMP_NUM_THREADS="1",
        OMP_WAIT_POLICY="PASSIVE",
        EYESURG_THREADS="1",
        EYESURG_LOG_LEVEL="WARNING",
        EYESURG_ZENOH__MODE="client",
        EYESURG_ZENOH__CONNECT=json.dumps([f"tcp/127.0.0.1:{port}"]),
    )


def _health(env: dict[str, str], *args: str) -> tuple[int, str, float]:
    t0 = time.monotonic()
    p = subprocess.run(
        [sys.executable, "-m", "eyesurg.cli", "health", *args],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    return p.returncode, p.stdout + p.stderr, time.monotonic() - t0


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_health_of_a_real_service_then_a_dead_one_then_no_router():
    port = free_port()
    env = _env(port)
    cli = [sys.executable, "-m", "eyesurg.cli"]
    router = subprocess.Popen([*cli, "router", "--listen", f"tcp/127.0.0.1:{port}"], env=env, cwd=ROOT)
    robot = subprocess.Popen([*cli, "robot"], env=env, cwd=ROOT)
    try:
        deadline = time.monotonic() + READY_S
        rc, out, _ = _health(env, "robot", "--min-hz", "2")
        while rc != 0 and time.monotonic() < deadline and robot.poll() is None:
            time.sleep(1.0)
            rc, out, _ = _health(env, "robot", "--min-hz", "2")
        assert rc == 0 and "robot: healthy" in out, out
        assert _health(env, "router")[0] == 0
        _stop(robot)
        rc, out, _ = _health(env, "robot")
        assert rc == 1 and "not alive" in out, out
        rc, out, _ = _health(env, "camera")  # never started
        assert rc == 1 and "UNHEALTHY" in out, out
    finally:
        _stop(robot)
        _stop(router)
    rc, out, took = _health(env, "router")
    assert rc == 1 and "no session with the router" in out, out
    assert took < 30, f"an absent router should fail the check fast, took {took:.0f} s"


@pytest.mark.parametrize("name", ["gateway"])
def test_gateway_health_needs_its_http_route(name):
    port = free_port()
    rc, out, _ = _health(_env(free_port()), name, "--url", f"http://127.0.0.1:{port}/healthz")
    assert rc == 1 and "healthz" in out, out
