"""Faults injected during a live procedure: real service processes on loopback Zenoh, the twin behind them.

Each test kills or restarts a real process while the needle is moving and checks what the robot
does, how fast, and that it says why.  Bounds (also in README "Reliability"):

* perception lost -> robot stopped within ``STOP_BOUND_S`` of the kill: inference killed (no
  microscope detections): the 0.5 s staleness limit plus one control period plus deceleration; OCT
  killed (detections go on): the workflow pauses once no B-scan arrived for 1.5 s
  (``bscan_stream_lost_s``; far from the retina an older B-scan still bounds the depth), plus the same;
* a restarted robot service comes back holding, never resuming a motion by itself;
* a restarted router: the services reconnect by themselves and data flows again;
* the gateway killed mid-navigation: the robot finishes the phase the operator started (it needs no
  gateway to be safe), then holds waiting for the next click; a restarted gateway shows the true state;
* stale or out-of-order B-scans injected on the bus: never a motion deeper on them.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from eyesurg.launcher import free_port, spawn, stack_env, twin_env
from eyesurg.runtime.live import LiveRig
from shared import messages as m
from shared import topics as tp
from shared.bus import ZenohBus, alive_services, open_session, zenoh_config

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
STOP_BOUND_S = {"inference": 1.0, "oct": 2.0}
MOVING_M_S = 20e-6
STILL_M_S = 2e-6

pytestmark = pytest.mark.skipif(
    not (ROOT / "models" / "microscope.json").is_file(), reason="trained weights not present (run `eyesurg train`)"
)


class Stack:
    """Router + services as separate processes, each restartable."""

    def __init__(self, tmp: Path, services: tuple[str, ...] = ("robot", "oct", "camera", "inference")) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.env = stack_env(
            self.port,
            {
                "EYESURG_LOG_LEVEL": "WARNING",
                **twin_env(),
                "EYESURG_CALIBRATION__PATH": str(tmp / "galvo.json"),
                "EYESURG_HTTP_PORT": str(free_port()),
            },
        )
        self.logs = tmp / "logs"
        self.logs.mkdir(exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.start("router")
        assert _wait(lambda: _listening(self.port), 10), "the router does not listen"
        for s in services:
            self.start(s)

    def start(self, name: str) -> None:
        # Through the launcher's spawn, so the services run at the priorities `make run` gives them (the
        # CNNs and twin rendering yield to robot control; without that, on a 2-core machine, the MPC misses
        # its real-time limit several cycles running and the supervisor stops with SOLVER_FAILED).
        args = ["router", "--listen", self.endpoint] if name == "router" else [name]
        self.procs[name] = spawn([PY, "-m", "eyesurg.cli", *args], self.env, self.logs, name)

    def kill(self, name: str) -> None:
        p = self.procs[name]
        p.send_signal(signal.SIGKILL)
        p.wait(10)

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def _listening(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def _speed(s: m.RobotState) -> float:
    return float(np.linalg.norm(s.twist[:3]))


def _wait(cond, timeout: float, step: float = 0.05) -> bool:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return True
        time.sleep(step)
    return bool(cond())


@pytest.fixture()
def stack(tmp_path):
    st = Stack(tmp_path)
    yield st
    st.close()


@pytest.fixture()
def live(stack):
    session = open_session(zenoh_config("peer", [stack.endpoint]))
    assert _wait(lambda: {"robot", "oct", "camera", "inference"} <= set(alive_services(session, timeout=0.5)), 90), (
        (stack.logs / "inference.log").read_text()[-2000:] if (stack.logs / "inference.log").exists() else ""
    )
    rig = LiveRig(session, "eye1")
    stops: list[m.SupervisorStop] = []
    bus = ZenohBus(session, "faults", alive=False)
    bus.subscribe(tp.SUPERVISOR_STOP, stops.append)
    yield rig, session, stops
    rig.close()
    bus.close()
    session.close()


def _navigating(rig: LiveRig) -> None:
    assert _wait(lambda: rig.perception() is not None and rig.detection() is not None, 60)
    assert _wait(lambda: rig.task() is not None, 10)
    if rig.task().state == "estopped":  # the robot service comes up latched
        rig.command("reset")
        assert _wait(lambda: rig.task().state == "wait_entry", 10), rig.task()
    rig.command("confirm_entry")
    assert _wait(lambda: rig.task() is not None and rig.task().state == "wait_microscope_goal", 10)
    det = rig.detection()
    goal = np.clip(np.asarray(det.tip_px) + np.array([-60.0, 40.0]), 80, [560, 400])
    reply = rig.goal("microscope", goal)
    assert reply.accepted, reply.message
    # Start is refused while the newest detection is not fresh and trusted (on a loaded one-machine stack
    # it can lag for a moment); the operator presses it again, as a person would.
    deadline = time.time() + 30
    while rig.task().state != "navigate" and time.time() < deadline:
        rig.command("start")
        _wait(lambda: rig.task().state == "navigate", 2.0)
    assert _wait(
        lambda: (
            rig.task().state == "navigate" and rig.robot_state() is not None and _speed(rig.robot_state()) > MOVING_M_S
        ),
        30,
    ), rig.task().message


def _time_to_still(rig: LiveRig, t0: float, timeout: float = 5.0) -> float:
    assert _wait(
        lambda: (
            rig.robot_state() is not None and rig.samples()[-1][0] > t0 + 0.05 and _speed(rig.robot_state()) < STILL_M_S
        ),
        timeout,
    )
    for t, _st, s in rig.samples():
        if t > t0 and _speed(s) < STILL_M_S:
            return t - t0
    return float("inf")


# Why it stopped: a supervisor stop on stale perception, or the workflow's own pause naming the lost
# stream.  The OCT service also hosts the microscope camera here (the paper's wiring), so with it gone
# the microscope detections usually go stale first.
WHY = {
    "inference": re.compile(r"STALE_|microscope detection|no B-scan perception"),
    "oct": re.compile(r"STALE_|microscope detection|no B-scan perception"),
}


@pytest.mark.slow  # needs navigation with the trained microscope net (see models/microscope.md)
@pytest.mark.parametrize("victim", ["inference", "oct"])
def test_perception_loss_stops_the_robot_and_waits_for_the_operator(stack, live, victim):
    rig, session, stops = live
    _navigating(rig)

    def lowering() -> bool:  # the fault: perception lost while the needle is being lowered
        t = rig.task()
        if t.state == "paused":
            rig.command("resume")
        return (
            t.state == "navigate"
            and "lowering" in t.message
            and rig.robot_state() is not None
            and _speed(rig.robot_state()) > MOVING_M_S
        )

    assert _wait(lowering, 120, step=0.1), rig.task()
    stops.clear()
    t_kill = time.time()
    stack.kill(victim)
    dt = _time_to_still(rig, t_kill)
    assert dt <= STOP_BOUND_S[victim], f"robot still moving {dt:.2f} s after {victim} died"
    assert _wait(lambda: rig.task().state == "paused", 3.0), rig.task()
    reasons = [s.code for s in stops] + [rig.task().message]
    assert any(WHY[victim].search(r) for r in reasons), reasons
    rig.command("resume")  # refused while perception is gone
    time.sleep(1.0)
    assert rig.task().state == "paused" and _speed(rig.robot_state()) < STILL_M_S
    stack.start(victim)
    assert _wait(lambda: victim in alive_services(session, timeout=0.5), 90)
    time.sleep(3.0)
    assert rig.task().state == "paused", "must not resume by itself"
    deadline = time.time() + 20  # refused until perception is fresh again; the operator presses again
    while rig.task().state != "navigate" and time.time() < deadline:
        rig.command("resume")
        _wait(lambda: rig.task().state == "navigate", 2.0)
    assert rig.task().state == "navigate", rig.task()
    print(f"{victim} killed: robot still after {dt * 1e3:.0f} ms")


@pytest.mark.slow
def test_restarted_robot_service_comes_back_holding(stack, live):
    rig, session, _ = live
    _navigating(rig)
    stack.kill("robot")
    stack.start("robot")
    assert _wait(lambda: "robot" in alive_services(session, timeout=0.5), 60)
    # The new process reports its own task state (the killed one was navigating).
    assert _wait(lambda: rig.task().state in ("wait_entry", "estopped"), 20), rig.task()
    s = rig.robot_state()
    assert s is not None and _speed(s) < STILL_M_S


def test_router_restart_sessions_reconnect(stack, live):
    rig, session, _ = live
    assert _wait(lambda: rig.robot_state() is not None, 20)
    stack.kill("router")
    time.sleep(1.0)
    stack.start("router")
    n0 = len(rig.samples())
    assert _wait(lambda: len(rig.samples()) > n0 + 50, 30), "robot state did not flow again"
    assert _wait(lambda: {"robot", "oct", "inference"} <= set(alive_services(session, timeout=0.5)), 30)
    for name in ("robot", "oct", "inference"):
        assert stack.procs[name].poll() is None, f"{name} had to restart"


@pytest.fixture()
def stack_gw(tmp_path):
    st = Stack(tmp_path, ("robot", "oct", "camera", "inference", "gateway"))
    yield st
    st.close()


def _gateway_state(stack: Stack) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{stack.env['EYESURG_HTTP_PORT']}/api/state", timeout=2) as r:
            return json.loads(r.read())
    except OSError:
        return None


@pytest.mark.slow  # needs live navigation: on a 2-core CI machine running the suite it pauses on stale perception
def test_gateway_death_leaves_the_robot_safe_and_a_new_gateway_shows_the_truth(stack_gw):
    stack = stack_gw
    session = open_session(zenoh_config("peer", [stack.endpoint]))
    rig = LiveRig(session, "eye1")
    try:
        assert _wait(
            lambda: {"robot", "oct", "camera", "inference", "gateway"} <= set(alive_services(session, timeout=0.5)), 90
        )
        _navigating(rig)
        stack.kill("gateway")
        # Navigation was started by the operator and is safe to finish without a UI; then it holds.
        assert _wait(lambda: rig.task().state in ("wait_bscan_goal", "paused"), 120), rig.task()
        time.sleep(1.0)
        assert _speed(rig.robot_state()) < STILL_M_S and rig.task().state in ("wait_bscan_goal", "paused")
        truth = rig.task().state
        stack.start("gateway")
        assert _wait(
            lambda: (
                (_gateway_state(stack) or {}).get("task", {}) is not None
                and ((_gateway_state(stack) or {}).get("task") or {}).get("state") == truth
            ),
            60,
        ), (_gateway_state(stack) or {}).get("task")
    finally:
        rig.close()
        session.close()


def _deeper_speed(s: m.RobotState) -> float:
    return float(-s.twist[2])  # along the OCT beam (-Z)


@pytest.mark.slow  # needs live navigation to the hover point (see above)
def test_stale_and_out_of_order_bscans_never_start_an_insertion(stack, live):
    """Navigation ends 30 µm above the ILM; then perception dies and a rogue publisher replays B-scan
    perceptions that go back in time (each captured earlier than the last, all older than the 0.5 s
    limit) and claim a good needle and layers.  The operator clicks a goal and presses start: the
    insertion is refused and the needle never goes deeper."""
    rig, session, stops = live
    _navigating(rig)

    def arrived() -> bool:  # the operator resumes a paused navigation, as the trial script does
        if rig.task().state == "paused":
            rig.command("resume")
        return rig.task().state == "wait_bscan_goal"

    assert _wait(arrived, 180, step=1.0), rig.task()
    good = rig.perception()
    stack.kill("inference")
    bus = ZenohBus(session, "inference", alive=False)
    try:
        z0 = rig.robot_state().tip_m[2]
        t0 = time.time()
        k = 0
        replies = []
        while time.time() - t0 < 4.0:
            b = m.BScanPerception(
                tip_px=good.tip_px,
                base_px=good.base_px,
                tool_confidence=0.95,
                tool_visible=True,
                ilm_row=good.ilm_row,
                rpe_row=good.rpe_row,
                layer_valid=good.layer_valid,
                geometry=good.geometry,
                bscan_seq=good.bscan_seq - k,
            )
            b.header.capture_time = time.time() - 0.6 - 0.05 * k  # older and older
            bus.publish(tp.BSCAN_PERCEPTION, b)
            if k % 10 == 5:
                col = float(good.tip_px[0]) + 20.0
                replies.append(rig.goal("bscan", np.array([col, float(good.rpe_row[int(col)]) - 10.0])))
                rig.command("start")
            k += 1
            time.sleep(0.03)
        s = rig.robot_state()
        assert z0 - s.tip_m[2] < 2e-6, f"tip went {(z0 - s.tip_m[2]) * 1e6:.1f} µm deeper on stale B-scans"
        assert rig.task().state not in ("insert", "inject"), rig.task()
    finally:
        bus.close()
