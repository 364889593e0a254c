"""``eyesurg health NAME``: exit 0 only if service NAME is alive on the bus and doing its job.

The deployment's healthchecks (``docker-compose.yml``) run it in each container, so a container
whose process runs but does nothing useful (a stalled control loop, an uncalibrated OCT, an
inference service without weights) is reported unhealthy and not just "running".  What each
service must show, from its liveliness token and the ``ServiceStatus`` it publishes every second
(``shared.bus``):

* robot: its state published at ``--min-hz`` or more (default 10 Hz; the control loop runs at 50);
* oct: B-scans published, and the galvo calibration ``ok`` (without it nothing is tracked);
* camera: frames published;
* inference: its networks loaded (``backend`` and ``networks`` in its status, set once the weights
  are), and while frames or B-scans reach it, detections coming out;
* gateway: its HTTP route ``/healthz`` answers, and it is on the bus;
* router: a session with this container's identity is accepted (authentication and all).

The session uses the service's own settings (``EYESURG_ZENOH__*``, so the container's identity
under access control) with a finite connection timeout: an absent router fails the check instead
of waiting for it.  The floor rates are far below what even a busy 2-core machine reaches, so a
check fails on a stopped stream, not on a slow machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from shared import messages as m
from shared import topics as tp


@dataclass(frozen=True)
class Expect:
    """What a healthy service shows in its status."""

    publishes: tuple[str, ...] = ()  # topic ids published at min_hz or more
    min_hz: float = 0.0
    info: dict[str, str] = field(default_factory=dict)  # info entries with exactly these values
    info_keys: tuple[str, ...] = ()  # info entries that must be there
    # While any of these inputs arrives (sub_hz > 0), one of the outputs must be published.
    fed: tuple[tuple[str, ...], tuple[str, ...]] = ((), ())


EXPECT: dict[str, Expect] = {
    "robot": Expect(publishes=(tp.ROBOT_STATE.id,), min_hz=10.0),
    "oct": Expect(publishes=(tp.BSCAN.id,), min_hz=2.0, info={"calibration": "ok"}),
    "camera": Expect(publishes=(tp.CAMERA_FRAME.id,), min_hz=2.0),
    "inference": Expect(
        info_keys=("backend", "networks"),
        fed=((tp.CAMERA_FRAME.id, tp.BSCAN.id), (tp.TOOL_DETECTION.id, tp.BSCAN_PERCEPTION.id)),
    ),
    "gateway": Expect(),
}
NAMES = ("router", *EXPECT)


def judge(expect: Expect, statuses: list[m.ServiceStatus], min_hz: float | None = None) -> str | None:
    """Why ``statuses`` (one service's, heard over a few seconds) are not healthy; None if they are.

    Rates are the best heard in the window (each status reports its service's own 2 s window), so
    a slow stream at a status boundary does not count as a stopped one.
    """
    if not statuses:
        return "no status heard"
    floor = expect.min_hz if min_hz is None else min_hz
    pub: dict[str, float] = {}
    sub: dict[str, float] = {}
    for st in statuses:
        for k, v in st.pub_hz.items():
            pub[k] = max(pub.get(k, 0.0), v)
        for k, v in st.sub_hz.items():
            sub[k] = max(sub.get(k, 0.0), v)
    info = statuses[-1].info
    for topic in expect.publishes:
        if pub.get(topic, 0.0) < max(floor, 1e-9):
            return f"{topic} at {pub.get(topic, 0.0):.1f} Hz, below {floor:g} Hz"
    for k, want in expect.info.items():
        if info.get(k) != want:
            return f"{k} is {info.get(k, 'not reported')!r}, not {want!r}"
    for k in expect.info_keys:
        if not info.get(k):
            return f"{k} not reported"
    inputs, outputs = expect.fed
    fed = [t for t in inputs if sub.get(t, 0.0) > 0]
    if fed and not any(pub.get(t, 0.0) > 0 for t in outputs):
        return f"receives {', '.join(fed)} but publishes none of {', '.join(outputs)}"
    return None


def listen_status(session: Any, service: str, seconds: float, prefix: str, rig: str) -> list[m.ServiceStatus]:
    """Every ``ServiceStatus`` of ``service`` heard in ``seconds``."""
    heard: list[m.ServiceStatus] = []
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        try:
            st = m.decode(sample.payload.to_bytes(), m.ServiceStatus)
        except m.DecodeError:
            return
        with lock:
            heard.append(st)

    sub = session.declare_subscriber(tp.status_key(service, prefix, rig), on_sample)
    time.sleep(seconds)
    sub.undeclare()
    with lock:
        return list(heard)


def http_ok(url: str, timeout: float = 3.0) -> str | None:
    """Why ``url`` is not answering ``{"ok": true}``; None if it is."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            body = json.loads(r.read() or b"{}")
    except (OSError, ValueError) as exc:
        return f"{url}: {exc}"
    return None if body.get("ok") is True else f"{url} answered {body!r}"


def open_checked(settings: Any, connect_timeout_s: float) -> Any:
    """A client session to the settings' router that gives up after ``connect_timeout_s``."""
    from shared.bus import open_session, zenoh_config

    z = settings.zenoh
    conf = zenoh_config("client", z.connect, config_file=z.config_file)
    conf.insert_json5("connect/timeout_ms", json.dumps(int(connect_timeout_s * 1000)))
    conf.insert_json5("connect/exit_on_failure", json.dumps(True))
    return open_session(conf)


def check(
    name: str, settings: Any, seconds: float, min_hz: float | None, url: str, opener: Callable[..., Any] = open_checked
) -> str | None:
    """Why service ``name`` is not healthy; None if it is."""
    from shared.bus import alive_services

    if name == "gateway":
        why = http_ok(url)
        if why:
            return why
    try:
        session = opener(settings, 3.0)
    except Exception as exc:  # zenoh raises its own error type for a refused or absent router
        return f"no session with the router: {exc}"
    try:
        if name == "router":
            return None if list(session.info.routers_zid()) else "connected, but not to a router"
        if name not in alive_services(session, settings.prefix, settings.rig):
            return "not alive on the bus"
        return judge(EXPECT[name], listen_status(session, name, seconds, settings.prefix, settings.rig), min_hz)
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    from shared.settings import ServiceSettings, SettingsError, load_settings

    ap = argparse.ArgumentParser(prog="eyesurg health", description=__doc__.split("\n")[0])
    ap.add_argument("service", choices=NAMES)
    ap.add_argument("--seconds", type=float, default=2.5, help="how long to listen to its status")
    ap.add_argument("--min-hz", type=float, default=None, help="floor of its main stream's rate")
    ap.add_argument("--url", default=None, help="the gateway's health route (default: loopback, $EYESURG_HTTP_PORT)")
    args = ap.parse_args(argv)
    try:
        settings = load_settings(ServiceSettings)
    except SettingsError as exc:
        print(exc, file=sys.stderr)
        return 2
    url = args.url or f"http://127.0.0.1:{os.environ.get('EYESURG_HTTP_PORT', '8000')}/healthz"
    why = check(args.service, settings, args.seconds, args.min_hz, url)
    if why is None:
        print(f"{args.service}: healthy", flush=True)
        return 0
    print(f"{args.service}: UNHEALTHY: {why}", flush=True)
    return 1
