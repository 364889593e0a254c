"""The operator UI in a real browser (Debian's Chromium, headless, driven by Playwright).

It loads the UI from a running gateway on loopback Zenoh, sees both live views update, tries a
bad goal and sees the message, confirms sclera entry, clicks a microscope goal, starts, sees the
workflow run and the robot move, presses the e-stop and sees the motion stop.  Screenshots go to
out/screenshots/ for a person to look at.

* ``test_ui_full_stack``: the whole stack, ``python -m eyesurg.cli up --port 0 --http-port P``.
* ``test_ui_with_stand_in_rig``: the gateway process alone, with test-side publishers
  (tests/gateway/fake_rig.py) standing in for the other services over real Zenoh.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[2]
SHOTS = ROOT / "out" / "screenshots"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def _wait_http(url: str, timeout: float, proc: subprocess.Popen | None = None) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process exited with {proc.returncode} before {url} answered")
        try:
            with urllib.request.urlopen(url, timeout=1.0) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.2)
    raise AssertionError(f"{url} did not answer within {timeout} s")


@pytest.fixture()
def browser_page():
    if not os.access(CHROMIUM, os.X_OK):
        pytest.fail(f"{CHROMIUM} is missing: run `make browser` (apt-get install chromium chromium-driver)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        yield page, errors
        browser.close()


def _wait_services(url: str, names: tuple[str, ...], timeout: float, proc: subprocess.Popen) -> None:
    import json

    deadline = time.time() + timeout
    alive: list[str] = []
    while time.time() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the stack exited ({proc.returncode}) before all services came up; alive: {alive}")
        try:
            with urllib.request.urlopen(url + "api/status", timeout=2.0) as r:
                services = json.load(r)["services"]
            alive = [n for n, v in services.items() if v["liveliness"]]
            if all(n in alive for n in names):
                return
        except OSError:
            pass
        time.sleep(0.5)
    raise AssertionError(f"services not alive within {timeout} s: want {names}, alive {alive}")


def _js(page, expr: str):
    return page.evaluate(expr)


def _wait_js(page, expr: str, timeout_s: float, what: str) -> None:
    """Wait for ``expr`` to be truthy in the page, failing at once if the server under test exits."""
    deadline = time.time() + timeout_s
    while True:
        if _SERVER and _SERVER[0].poll() is not None:
            raise AssertionError(f"the server under test exited ({_SERVER[0].returncode}) while waiting for {what}")
        try:
            page.wait_for_function(expr, timeout=1000)
            return
        except Exception as exc:
            if "Timeout" not in type(exc).__name__ or time.time() > deadline:
                state = _js(
                    page,
                    "JSON.stringify({task: gw.state && gw.state.task, robot: gw.state && gw.state.robot && "
                    "gw.state.robot.q, frames: gw.frames, goal: gw.lastGoal})",
                )
                raise AssertionError(f"timed out waiting for {what}; UI state: {state}") from exc


_SERVER: list[subprocess.Popen] = []  # the process serving the UI, while a test runs


def _task_state(page) -> str:
    return _js(page, "gw.state && gw.state.task ? gw.state.task.state : ''")


def _robot_q(page) -> list[float] | None:
    return _js(page, "gw.state && gw.state.robot ? gw.state.robot.q : null")


def run_procedure(page, errors: list[str], url: str, tag: str, timeout_s: float) -> None:
    SHOTS.mkdir(parents=True, exist_ok=True)
    page.goto(url)
    # Both live views update.
    _wait_js(page, "window.gw && gw.frames.microscope > 2 && gw.frames.bscan > 2 && gw.state", timeout_s, "live views")
    f0 = _js(page, "({m: gw.frames.microscope, b: gw.frames.bscan, dm: gw.drawn.microscope, db: gw.drawn.bscan})")
    _wait_js(
        page,
        f"gw.frames.microscope > {f0['m'] + 5} && gw.frames.bscan > {f0['b'] + 3} && "
        f"gw.drawn.microscope > {f0['dm']} && gw.drawn.bscan > {f0['db']}",
        timeout_s,
        "views to keep updating",
    )
    _wait_js(page, "gw.state.task && gw.state.task.state", timeout_s, "the workflow state")

    # A goal the workflow is not waiting for (or that is invalid) is refused with a message at the click.
    _wait_js(page, "gw.state.perception || gw.state.views.bscan.width > 0", timeout_s, "B-scan geometry")
    xy = _js(page, "gw.views.bscan.toClient([gw.state.views.bscan.width * 0.5, 2])")  # far above the ILM
    page.mouse.click(xy[0], xy[1])
    _wait_js(page, "gw.lastGoal !== null", 10, "the goal reply")
    assert _js(page, "gw.lastGoal.accepted") is False
    assert page.inner_text("#goal-msg").strip() != ""

    # The robot service starts with its e-stop latched (restart-safe): the operator resets it first.
    if _task_state(page) == "estopped":
        page.click("button[data-action=reset]")
        _wait_js(page, "gw.state.task.state === 'wait_entry'", timeout_s, "wait_entry after the reset")
    # Sclera entry, then the microscope goal a little away from the needle tip.
    if _task_state(page) == "wait_entry":
        page.click("button[data-action=confirm_entry]")
        _wait_js(page, "gw.state.task.state === 'wait_microscope_goal'", timeout_s, "wait_microscope_goal")
    _wait_js(page, "gw.state.tool && gw.state.tool.visible", timeout_s, "a tool detection")
    goal = _js(
        page,
        """(() => { const t = gw.state.tool.tip, v = gw.state.views.microscope;
        return [Math.min(v.width - 20, Math.max(20, t[0] - 60)), Math.min(v.height - 20, Math.max(20, t[1] + 40))]; })()""",
    )
    xy = _js(page, f"gw.views.microscope.toClient({goal})")
    _js(page, "gw.lastGoal = null")
    page.mouse.click(xy[0], xy[1])
    _wait_js(page, "gw.lastGoal !== null", 10, "the goal reply")
    reply = _js(page, "gw.lastGoal")
    assert reply["accepted"], reply
    _wait_js(page, "gw.state.task.microscope_goal !== null", timeout_s, "the goal in the task state")

    # Start: the workflow runs and the robot moves.
    q0 = _robot_q(page)
    # Start is refused while the newest detection is not fresh and trusted (on a loaded one-machine
    # stack it can lag); the operator presses it again, as a person would.
    deadline = time.time() + timeout_s
    while True:
        page.click("button[data-action=start]")
        try:
            _wait_js(page, "gw.state.task.state === 'navigate'", 3.0, "navigation to start")
            break
        except AssertionError:
            if time.time() > deadline:
                raise
    _wait_js(
        page,
        f"""(() => {{ const q = gw.state.robot && gw.state.robot.q, q0 = {q0};
        return q && q0 && Math.hypot(q[0] - q0[0], q[1] - q0[1], q[2] - q0[2]) > 2e-6; }})()""",
        timeout_s,
        "the robot to move",
    )
    time.sleep(0.5)
    page.screenshot(path=str(SHOTS / f"ui-{tag}-procedure.png"))

    # The e-stop (keyboard): the workflow stops and so does the robot.
    page.keyboard.press("Space")
    _wait_js(page, "gw.state.robot.estop === true || gw.state.task.state === 'estopped'", 10, "the e-stop")
    assert _js(page, "gw.estopSent") >= 1
    time.sleep(0.5)  # let any command in flight land
    qa = _robot_q(page)
    time.sleep(1.0)
    qb = _robot_q(page)
    # Navigation moves at >= 100 µm/s; stopped means under 2 µm in a second (sensor noise aside).
    assert max(abs(a - b) for a, b in zip(qa[:3], qb[:3])) < 2e-6, (qa, qb)
    assert "E-STOP" in page.inner_text("#banner-state").upper() or "ESTOP" in page.inner_text("#banner-state").upper()
    page.screenshot(path=str(SHOTS / f"ui-{tag}-estop.png"))

    # The latency monitor page.
    page.goto(url + "monitor")
    _wait_js(page, "window.gwMonitor && gwMonitor.polls >= 3", 20, "the monitor to poll")
    time.sleep(1.0)
    page.screenshot(path=str(SHOTS / f"monitor-{tag}.png"), full_page=True)
    assert not errors, errors


def test_ui_with_stand_in_rig(browser_page, zenoh_router, peer_factory, stack_env):
    from fake_rig import FakeRig

    from eyesurg.launcher import free_port, stop_all

    page, errors = browser_page
    http = free_port()
    env = dict(stack_env, EYESURG_HTTP_PORT=str(http))
    gw = subprocess.Popen([sys.executable, "-m", "eyesurg.cli", "gateway"], env=env, cwd=ROOT)
    _SERVER[:] = [gw]
    rig = None
    try:
        url = f"http://127.0.0.1:{http}/"
        _wait_http(url + "healthz", 30, gw)
        rig = FakeRig({n: peer_factory() for n in ("camera", "oct", "inference", "robot", "trials")}).start()
        run_procedure(page, errors, url, "stand-in", timeout_s=30)
    finally:
        _SERVER.clear()
        if rig is not None:
            rig.close()
        stop_all([gw])


def test_a_token_link_works_in_an_already_open_tab(browser_page, stack_env):
    from eyesurg.launcher import free_port, stop_all

    page, errors = browser_page
    http = free_port()
    env = dict(stack_env, EYESURG_HTTP_PORT=str(http), EYESURG_REQUIRE_TOKEN="true", EYESURG_OPERATOR_TOKEN="t0ken-abc")
    gw = subprocess.Popen([sys.executable, "-m", "eyesurg.cli", "gateway"], env=env, cwd=ROOT)
    _SERVER[:] = [gw]
    try:
        url = f"http://127.0.0.1:{http}/"
        _wait_http(url + "healthz", 30, gw)
        page.goto(url)
        _wait_js(page, "document.getElementById('auth-badge').textContent.includes('locked')", 20, "viewer, locked")
        page.evaluate("location.hash = '#token=t0ken-abc'")
        _wait_js(page, "document.getElementById('auth-badge').textContent === 'operator'", 10, "the token taken")
        assert _js(page, "location.hash") == "" and _js(page, "gw.token") == "t0ken-abc"
        assert not errors, errors
    finally:
        _SERVER.clear()
        stop_all([gw])


def _full_stack_available() -> bool:
    return all(
        importlib.util.find_spec(f"services.{s}.service") is not None for s in ("robot", "oct", "camera", "inference")
    )


#: The workflow starts navigating only on a microscope detection under 0.5 s old (capture to receipt,
#: ``perception.detection_stale_s``).  A frame waits for the latest-only loop to finish the call in
#: progress, then takes one call itself: its age is up to two calls, so a call must stay under 250 ms.
MAX_MICROSCOPE_FORWARD_MS = 250.0


#: The same bound as a live rate: a call under 250 ms is more than 4 detections per second.
MIN_LIVE_MICROSCOPE_HZ = 1e3 / MAX_MICROSCOPE_FORWARD_MS


def _live_microscope_hz(url: str, seconds: float = 20.0) -> float:
    """The inference service's microscope detection rate in the running stack while it also processes
    B-scans (its status, 2 s windows): the median reading over ``seconds``."""
    import json

    readings: list[float] = []
    deadline = time.time() + 3 * seconds
    while time.time() < deadline and len(readings) < seconds:
        try:
            with urllib.request.urlopen(url + "api/status", timeout=2.0) as r:
                info = json.load(r)["services"].get("inference", {}).get("info", {})
            if float(info.get("rate.bscan_hz", 0.0)) > 0:  # both loops busy, as during the procedure
                readings.append(float(info.get("rate.microscope_hz", 0.0)))
        except (OSError, ValueError):
            pass
        time.sleep(1.0)
    return float(np.median(readings)) if readings else 0.0


def _microscope_forward_ms() -> float:
    from services.inference.backend import cpu_backend_record
    from services.inference.engine import resolve_size

    rec = cpu_backend_record(1, resolve_size("auto", "cpu"))
    return float(rec["forward_ms"][rec["path"]])


@pytest.mark.skipif(not _full_stack_available(), reason="robot/oct/inference services not built yet")
def test_ui_full_stack(browser_page, tmp_path):
    """The whole stack on the twin (``eyesurg up``): the robot moves only once the microscope net sees the
    needle and the workflow trusts its perception, so this is the UI's end-to-end check (about 25 s)."""
    from eyesurg.launcher import free_port, stop_all

    ms = _microscope_forward_ms()
    if ms > MAX_MICROSCOPE_FORWARD_MS:
        pytest.skip(
            f"this CPU runs the microscope network in {ms:.0f} ms on one thread (> {MAX_MICROSCOPE_FORWARD_MS:.0f} ms): "
            "its detections reach the robot older than the 0.5 s the workflow needs to start, so the procedure "
            "cannot start on this machine (docs/perception.md)"
        )
    page, errors = browser_page
    http = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), EYESURG_LOG_LEVEL="WARNING")
    stack = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "eyesurg.cli",
            "up",
            "--port",
            "0",
            "--http-port",
            str(http),
            "--logs",
            str(tmp_path / "logs"),
        ],
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    _SERVER[:] = [stack]
    try:
        url = f"http://127.0.0.1:{http}/"
        link = stack.stdout.readline() if stack.stdout else ""  # first line: the UI's operator link
        assert "#token=" in link, f"eyesurg up printed no operator link: {link!r}"
        _wait_http(url + "healthz", 120, stack)
        _wait_services(url, ("robot", "oct", "camera", "inference", "gateway"), 180, stack)
        hz = _live_microscope_hz(url)
        if hz < MIN_LIVE_MICROSCOPE_HZ:  # the network alone is fast enough, beside the rest of the stack it is not
            pytest.skip(
                f"in the running stack the microscope network delivers {hz:.1f} detections/s "
                f"(< {MIN_LIVE_MICROSCOPE_HZ:.0f}): they reach the robot older than the 0.5 s the workflow needs "
                "to start, so the procedure cannot start on this machine (docs/perception.md)"
            )
        page.goto(url + "#token=" + link.split("#token=", 1)[1].split()[0])  # the tab keeps it (sessionStorage)
        run_procedure(page, errors, url, "full-stack", timeout_s=180)
    except BaseException:
        for log in sorted((tmp_path / "logs").glob("*.log")):
            print(f"----- {log.name}\n{log.read_text()[-3000:]}")
        raise
    finally:
        _SERVER.clear()
        stop_all([stack], timeout=15)
