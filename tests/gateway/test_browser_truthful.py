"""The operator UI never misleads (Chromium, headless, driven by Playwright), on the stand-in rig.

Each check drives the gateway process with the stand-in rig (tests/gateway/fake_rig.py) over real
Zenoh and reads what the operator sees:

* a view's "click here" hint is lit only where the robot would take the click (not while paused on
  a stale B-scan perception, nor in any other state that refuses a goal in that view);
* the banner shows a stop only while it is current: after an e-stop and its reset it is gone;
* the microscope view shows the live tip-goal distance (px) while navigating;
* a command the robot refuses is reported as refused, with the robot's reason, not as sent;
* a B-scan click in the wrong phase says which phase takes it.

Screenshots go to out/screenshots/ for a person to look at.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
import test_browser
from test_browser import ROOT, SHOTS, _js, _wait_http, _wait_js, browser_page  # noqa: F401 (a fixture)

pytestmark = pytest.mark.browser

#: The code tree the gateway process runs from (another tree's gateway can be tried against these checks).
GATEWAY_ROOT: Path = ROOT


@pytest.fixture()
def ui(browser_page, zenoh_router, peer_factory, stack_env):  # noqa: F811 (the fixture imported above)
    """The page on a gateway process fed by the stand-in rig: yields (page, rig)."""
    from fake_rig import FakeRig

    from eyesurg.launcher import free_port, stop_all

    page, errors = browser_page
    http = free_port()
    env = dict(stack_env, EYESURG_HTTP_PORT=str(http), PYTHONPATH=str(GATEWAY_ROOT))
    gw = subprocess.Popen([sys.executable, "-m", "eyesurg.cli", "gateway"], env=env, cwd=GATEWAY_ROOT)
    test_browser._SERVER[:] = [gw]
    rig = None
    try:
        url = f"http://127.0.0.1:{http}/"
        _wait_http(url + "healthz", 30, gw)
        rig = FakeRig({n: peer_factory() for n in ("camera", "oct", "inference", "robot", "trials")}).start()
        page.goto(url)
        _wait_js(page, "window.gw && gw.state && gw.state.task && gw.state.tool", 30, "the UI state")
        yield page, rig
        assert not errors, errors
    finally:
        test_browser._SERVER.clear()
        if rig is not None:
            rig.close()
        stop_all([gw])


def _state_is(page, state: str, timeout_s: float = 15) -> None:
    _wait_js(page, f"gw.state.task && gw.state.task.state === '{state}'", timeout_s, f"the workflow in '{state}'")


def _press(page, action: str) -> dict:
    _js(page, "gw.lastCommand = null")
    page.click(f"button[data-action={action}]")
    _wait_js(page, "gw.lastCommand !== null", 10, f"the reply to {action}")
    return _js(page, "gw.lastCommand")


def _lit(page, view: str) -> bool:
    return bool(_js(page, f"document.getElementById('hint-{view}').classList.contains('now')"))


def _hints_settle(page) -> None:
    """Two more state messages: the DOM shows the newest state, not the one before the last change."""
    n = _js(page, "gw.stateMsgs")
    _wait_js(page, f"gw.stateMsgs > {n + 2}", 5, "two more state messages")


def _click_microscope_goal(page, dx: float = -60.0, dy: float = 40.0) -> None:
    goal = _js(page, f"[gw.state.tool.tip[0] + ({dx}), gw.state.tool.tip[1] + ({dy})]")
    xy = _js(page, f"gw.views.microscope.toClient({goal})")
    _js(page, "gw.lastGoal = null")
    page.mouse.click(xy[0], xy[1])
    _wait_js(page, "gw.lastGoal !== null", 10, "the goal reply")
    assert _js(page, "gw.lastGoal.accepted"), _js(page, "gw.lastGoal")


def _navigate(page) -> None:
    """From wait_entry: confirm the sclera entry, click a microscope goal, start navigating."""
    assert _press(page, "confirm_entry")["ok"]
    _state_is(page, "wait_microscope_goal")
    _click_microscope_goal(page)
    _wait_js(page, "gw.state.task.microscope_goal !== null", 10, "the goal in the task state")
    assert _press(page, "start")["ok"]
    _state_is(page, "navigate")


def test_hints_light_only_where_a_click_would_be_taken(ui):
    page, rig = ui
    _state_is(page, "wait_entry")
    _hints_settle(page)
    assert not _lit(page, "microscope") and not _lit(page, "bscan")
    assert _press(page, "confirm_entry")["ok"]
    _state_is(page, "wait_microscope_goal")
    _hints_settle(page)
    assert _lit(page, "microscope") and not _lit(page, "bscan")
    _click_microscope_goal(page)
    assert _press(page, "start")["ok"]
    _state_is(page, "navigate")
    _hints_settle(page)
    assert not _lit(page, "bscan")

    # Paused on a stale B-scan perception: the request names the B-scan, but no B-scan goal is taken.
    rig.stale_bscan = True
    with rig.lock:
        rig.pause("navigation paused: B-scan perception is 612 ms old")
    _state_is(page, "paused")
    _hints_settle(page)
    assert "B-scan" in _js(page, "gw.state.task.waiting_for")
    assert not _lit(page, "bscan") and not _lit(page, "microscope")
    page.screenshot(path=str(SHOTS / "ui-truthful-paused-stale-bscan.png"))

    # Resumed, the needle reaches the goal: now, and only while its perception is fresh, the B-scan takes a goal.
    rig.stale_bscan = False
    assert _press(page, "resume")["ok"]
    _state_is(page, "wait_bscan_goal", 30)
    _hints_settle(page)
    assert _lit(page, "bscan") and not _lit(page, "microscope")
    rig.stale_bscan = True
    _wait_js(page, "!document.getElementById('hint-bscan').classList.contains('now')", 10, "the hint off when stale")
    assert "old" in page.inner_text("#hint-bscan")


def test_the_banner_shows_only_the_current_stop(ui):
    page, rig = ui
    _navigate(page)
    page.keyboard.press("Space")  # the keyboard e-stop
    _state_is(page, "estopped")
    _wait_js(page, "document.getElementById('banner-stop').textContent.includes('estop')", 10, "the stop shown")
    assert _press(page, "reset")["ok"]
    _state_is(page, "aborted")
    _wait_js(page, "document.getElementById('banner-stop').textContent === ''", 10, "the reset stop gone")
    assert _press(page, "new_trial")["ok"]
    _state_is(page, "wait_microscope_goal")
    _click_microscope_goal(page, dx=60.0, dy=-40.0)
    assert _press(page, "start")["ok"]
    _state_is(page, "navigate")
    t_end = time.time() + 1.5
    while time.time() < t_end:  # through the navigation, the old stop stays out of the banner
        assert page.inner_text("#banner-stop").strip() == "", page.inner_text("#banner-stop")
        time.sleep(0.2)
    assert "estop" in page.inner_text("#task-stop")  # the workflow card keeps the last stop, as such
    page.screenshot(path=str(SHOTS / "ui-truthful-after-reset.png"))


def test_the_microscope_view_shows_the_live_tip_goal_distance(ui):
    page, rig = ui
    _navigate(page)
    pattern = re.compile(r"tip → goal\s+(\d+) px")
    seen: list[float] = []
    t_end = time.time() + 1.2
    while time.time() < t_end and _js(page, "gw.state.task.state") == "navigate":
        text = _js(page, "gw.info.microscope[0] || ''")
        m = pattern.search(text)
        assert m, f"the microscope view says {text!r} while navigating"
        seen.append(float(m.group(1)))
        time.sleep(0.15)
    # The goal is 72 px from where the tip started; the tip moves towards it, and the figure with it.
    assert len(seen) >= 3 and seen[0] <= 75 and seen[-1] < seen[0], seen
    page.screenshot(path=str(SHOTS / "ui-truthful-navigating.png"))


def test_a_refused_command_shows_the_refusal_and_its_reason(ui):
    page, rig = ui
    _state_is(page, "wait_entry")
    reply = _press(page, "pause")
    assert reply["ok"] is False and reply["status"] == 409, reply
    msg = page.inner_text("#goal-msg")
    assert "pause refused by the robot" in msg and "nothing to pause in state 'wait_entry'" in msg, msg
    assert "bad" in page.get_attribute("#goal-msg", "class")
    page.screenshot(path=str(SHOTS / "ui-truthful-refused-command.png"))
    reply = _press(page, "confirm_entry")  # a command the robot takes is green
    assert reply["ok"] is True and "ok" in page.get_attribute("#goal-msg", "class").split()


def test_a_bscan_click_in_the_wrong_phase_says_which_phase_takes_it(ui):
    page, rig = ui
    rig.no_layers = True  # far from the retina: no layers segmented yet
    _navigate(page)
    _wait_js(page, "gw.state.perception && gw.state.perception.ilm.every((x) => x === null)", 10, "no layers")
    xy = _js(page, "gw.views.bscan.toClient([300, 600])")
    _js(page, "gw.lastGoal = null")
    page.mouse.click(xy[0], xy[1])
    _wait_js(page, "gw.lastGoal !== null", 10, "the goal reply")
    goal = _js(page, "gw.lastGoal")
    assert goal["accepted"] is False and goal["status"] == 409, goal
    msg = page.inner_text("#goal-msg")
    assert "waits for the subretinal goal" in msg and "'wait_bscan_goal'" in msg and "'navigate'" in msg, msg
    assert "layers" not in msg
    page.screenshot(path=str(SHOTS / "ui-truthful-wrong-phase-click.png"))
