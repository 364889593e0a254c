"""What the gateway keeps: the latest of each message it hears, the operator's event log, previews.

``StateCache`` is fed by the bus callbacks (see ``wiring.BusWiring``), which run on transport
threads: every message is recorded at once and its header goes to the ``LatencyMonitor``; preview
frames fan out to the browsers' latest-only slots.  B-scans themselves are never taken: the scan
line and B-scan size come with each B-scan perception (it carries its B-scan's geometry).  One
lock guards the state and the monitor, and nothing here waits on a browser.  ``snapshot`` copies
what one UI update needs (see ``ui_state``).

Everything kept is bounded by construction: one latest message per topic, ``MAX_PERCEPTIONS``
perceptions, ``MAX_EVENTS`` events, ``settings.max_trials`` trials, the rig's services plus
``latency.MAX_OTHER_SERVICES`` others (status and liveliness), and messages bounded by their
schemas; so are the responses built from it.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from shared import messages as m
from shared import topics as tp
from shared.clock import Clock

from .latency import LatencyMonitor, admit_service, keep_status
from .previews import Frame, PreviewChannel
from .settings import GatewaySettings
from .ui_state import services_view

VIEWS = {"microscope": tp.CAMERA_PREVIEW, "bscan": tp.BSCAN_PREVIEW}
MAX_PERCEPTIONS = 64
MAX_EVENTS = 100
UI_TRIALS = 20  # the last trials and events one UI update carries
UI_EVENTS = 30
MAX_EVENT_CHARS = 300  # an event's text (bus messages quote texts of up to 4096 characters)
#: Workflow states a supervisor stop or e-stop leaves it in until the operator acts.
STOPPED_STATES = ("estopped", "paused")


@dataclass
class ScanInfo:
    geometry: m.ScanGeometry
    width: int
    height: int
    seq: int
    recv_time: float


@dataclass(frozen=True)
class Snapshot:
    """A copy of everything one UI update shows, taken at ``t`` (gateway clock)."""

    t: float
    services: dict[str, Any]
    models: dict[str, str]
    detection: tuple[float, m.ToolDetection] | None
    perception: tuple[float, m.BScanPerception] | None
    scan: ScanInfo | None
    robot: tuple[float, m.RobotState] | None
    task: tuple[float, m.TaskState] | None
    stop: tuple[float, m.SupervisorStop] | None
    stop_current: bool  # the workflow has not moved on from that stop, nor the robot resumed since
    calibration: tuple[float, m.Calibration] | None
    command: tuple[float, m.RobotCommand] | None
    trials: list[tuple[float, m.TrialRecord]]
    events: list[dict[str, Any]]
    rates: dict[str, float | None]
    dims: dict[str, tuple[int, int]]


class StateCache:
    def __init__(self, settings: GatewaySettings, clock: Clock, service: str) -> None:
        self.settings = settings
        self.clock = clock
        self.service = service  # the gateway's own name: always alive in its own view
        self.monitor = LatencyMonitor(settings.latency_window_s, settings.rate_window_s, settings.status_max_age_s)
        self.previews = {view: PreviewChannel(view) for view in VIEWS}
        self._lock = threading.Lock()
        self.detection: tuple[float, m.ToolDetection] | None = None
        self.perceptions: collections.OrderedDict[int, tuple[float, m.BScanPerception]] = collections.OrderedDict()
        self.scan: ScanInfo | None = None
        self.robot: tuple[float, m.RobotState] | None = None
        self.command: tuple[float, m.RobotCommand] | None = None
        self.task: tuple[float, m.TaskState] | None = None
        self.stop: tuple[float, m.SupervisorStop] | None = None
        self.stop_current = False
        self.calibration: tuple[float, m.Calibration] | None = None
        self.trials: collections.deque[tuple[float, m.TrialRecord]] = collections.deque(maxlen=settings.max_trials)
        self.status: dict[str, tuple[float, m.ServiceStatus]] = {}
        self.alive: set[str] = set()
        self.events: collections.deque[dict[str, Any]] = collections.deque(maxlen=MAX_EVENTS)
        self._event_id = 0

    def now(self) -> float:
        return self.clock.now()

    # ------------------------------------------------------------------------- recording

    def _observe(self, topic: tp.Topic, msg: m.Message, **kw: Any) -> float:
        now = self.now()
        with self._lock:
            self.monitor.observe(topic.id, msg.header, now, **kw)
        return now

    def on_preview(self, view: str, msg: m.JpegImage) -> None:
        now = self._observe(VIEWS[view], msg)
        if not msg.jpeg:
            return
        self.previews[view].publish(Frame(msg.jpeg, msg.header.seq, msg.width, msg.height, now))

    def on_detection(self, msg: m.ToolDetection) -> None:
        now = self._observe(tp.TOOL_DETECTION, msg)
        with self._lock:
            self.detection = (now, msg)

    def on_perception(self, msg: m.BScanPerception) -> None:
        now = self._observe(tp.BSCAN_PERCEPTION, msg)
        with self._lock:
            self.perceptions[msg.bscan_seq] = (now, msg)
            self.perceptions.move_to_end(msg.bscan_seq)
            while len(self.perceptions) > MAX_PERCEPTIONS:
                self.perceptions.popitem(last=False)
            g = msg.geometry
            self.scan = ScanInfo(g, int(g.n_alines), int(g.n_depth), int(msg.bscan_seq), now)

    def on_robot(self, msg: m.RobotState) -> None:
        now = self._observe(tp.ROBOT_STATE, msg)
        with self._lock:
            self.robot = (now, msg)
            stop = self.stop[1] if self.stop else None
            # Robot state and stop come from the robot's clock: a state sent after the stop, enabled and
            # not e-stopped, says the stop is over (whatever order the two arrived in).
            if stop is not None and msg.operating_state == "ENABLED" and not msg.estop:
                if msg.header.capture_time > stop.header.capture_time:
                    self.stop_current = False

    def on_command(self, msg: m.RobotCommand) -> None:
        now = self._observe(tp.ROBOT_COMMAND, msg, bscan_seq=msg.bscan_seq)
        with self._lock:
            self.command = (now, msg)

    def on_task(self, msg: m.TaskState) -> None:
        now = self._observe(tp.TASK_STATE, msg)
        with self._lock:
            prev = self.task[1] if self.task else None
            self.task = (now, msg)
            if prev is not None and prev.state != msg.state and msg.state not in STOPPED_STATES:
                self.stop_current = False  # the workflow moved on: the stop is history
        if prev is None or prev.state != msg.state:
            self.event(
                "info", f"workflow: {msg.state}" + (f" (waiting for {msg.waiting_for})" if msg.waiting_for else "")
            )

    def on_stop(self, msg: m.SupervisorStop) -> None:
        now = self._observe(tp.SUPERVISOR_STOP, msg)
        with self._lock:
            self.stop = (now, msg)
            self.stop_current = True
        self.event("error", f"supervisor stop [{msg.code}]: {msg.message}")

    def on_calibration(self, msg: m.Calibration) -> None:
        now = self._observe(tp.CALIBRATION, msg)
        with self._lock:
            self.calibration = (now, msg)

    def on_trial(self, msg: m.TrialRecord) -> None:
        now = self._observe(tp.TRIAL_RECORD, msg)
        with self._lock:
            self.trials.append((now, msg))
        self.event("info", f"trial {msg.trial_id}: {'success' if msg.success else 'failed: ' + msg.failure}")

    def on_status(self, st: m.ServiceStatus) -> None:
        """A service's periodic status (from the bus, or injected by tests and in-process runs)."""
        now = self.now()
        with self._lock:
            if keep_status(self.status, st.service, now, self.settings.status_max_age_s):
                self.status[st.service] = (now, st)
            self.monitor.observe_status(st, now)

    def on_liveliness(self, service: str, alive: bool) -> None:
        with self._lock:
            if not alive:
                self.alive.discard(service)
            elif admit_service(self.alive, service):
                self.alive.add(service)
            else:
                return  # one more unknown service than the gateway keeps track of
        self.event("info" if alive else "warn", f"service {service} {'is alive' if alive else 'left'}")

    def event(self, level: str, text: str) -> None:
        """Add a line to the operator's event log."""
        if len(text) > MAX_EVENT_CHARS:
            text = text[: MAX_EVENT_CHARS - 1] + "…"
        with self._lock:
            now = self.now()
            if self.events and self.events[-1]["text"] == text and now - self.events[-1]["t"] < 1.0:
                return  # the same thing twice at once (e.g. an e-stop sent over two paths)
            self._event_id += 1
            self.events.append({"id": self._event_id, "t": now, "level": level, "text": text})

    # --------------------------------------------------------------------------- reading

    def image_dims(self, view: str) -> tuple[int, int]:
        """(width, height) of the coordinate frame goals are given in, 0 if unknown."""
        with self._lock:
            if view == "microscope":
                if self.detection is not None:
                    d = self.detection[1]
                    return d.image_width, d.image_height
            else:
                if self.scan is not None and self.scan.width > 0:
                    return self.scan.width, self.scan.height
                if self.perceptions:
                    g = next(reversed(self.perceptions.values()))[1].geometry
                    return g.n_alines, g.n_depth
            f = self.previews[view].latest
            return (f.width, f.height) if f is not None else (0, 0)

    def task_state(self) -> str | None:
        """The workflow state the robot reported last (None before its first task state)."""
        with self._lock:
            return self.task[1].state if self.task is not None else None

    def perception_for(self, bscan_seq: int | None) -> m.BScanPerception | None:
        """The perception of that B-scan if still kept, else the latest one."""
        with self._lock:
            if bscan_seq is not None and bscan_seq in self.perceptions:
                return self.perceptions[bscan_seq][1]
            if not self.perceptions:
                return None
            return next(reversed(self.perceptions.values()))[1]

    def services(self, now: float) -> dict[str, Any]:
        with self._lock:
            alive = set(self.alive)
            status = dict(self.status)
        return services_view(alive, status, now, self.settings.status_max_age_s, self.service)

    def models(self) -> dict[str, str]:
        """Model versions: from the latest detection and perception, then the inference status."""
        with self._lock:
            out: dict[str, str] = {}
            if self.detection is not None and self.detection[1].model_version:
                out["microscope"] = self.detection[1].model_version
            if self.perceptions:
                p = next(reversed(self.perceptions.values()))[1]
                if p.model_version:
                    out["bscan"] = p.model_version
            inf = self.status.get("inference")
            if inf is not None:
                for k, v in inf[1].info.items():
                    if "model" in k or "version" in k:
                        out.setdefault(k, v)
            return out

    def snapshot(self) -> Snapshot:
        now = self.now()
        services = self.services(now)
        models = self.models()
        with self._lock:
            copied: dict[str, Any] = dict(
                detection=self.detection,
                perception=next(reversed(self.perceptions.values())) if self.perceptions else None,
                scan=self.scan,
                robot=self.robot,
                task=self.task,
                stop=self.stop,
                stop_current=self.stop_current,
                calibration=self.calibration,
                trials=list(self.trials)[-UI_TRIALS:],
                events=list(self.events)[-UI_EVENTS:],
                command=self.command,
                rates={view: self.monitor.gateway_hz(topic.id, now) for view, topic in VIEWS.items()},
            )
        dims = {view: self.image_dims(view) for view in ("microscope", "bscan")}
        return Snapshot(t=now, services=services, models=models, dims=dims, **copied)

    def monitor_snapshot(self, own_status: Callable[[], m.ServiceStatus]) -> dict[str, Any]:
        """The latency monitor's figures, with the gateway's own status (``own_status()``) counted in."""
        now = self.now()
        own = own_status()
        with self._lock:
            self.monitor.observe_status(own, now)
            snap = self.monitor.snapshot(now)
        snap["previews"] = {v: c.totals() for v, c in self.previews.items()}
        return snap
