"""The gateway's bus side: what it subscribes to, what it keeps, and the commands it sends.

``GatewayCore`` subscribes with callbacks (every message seen once, at once) to the previews,
detections, B-scan perception, robot and task state, robot commands, supervisor stops,
calibration, trial records and, on Zenoh, every service's status and liveliness.  B-scans come
through a latest-only slot polled at the state rate: only their geometry and size are kept, their
images are never decoded for display nor re-encoded.  The core keeps only the latest of each,
feeds the headers to the ``LatencyMonitor``, fans previews out to the browsers' latest-only
slots, and turns operator actions into bus messages (goals are queries: the robot decides).

Bus callbacks run on transport threads; one lock guards the state, and nothing here waits on a
browser.
"""
from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import BaseBus

from .goals import GoalVerdict, check_bscan_goal, check_microscope_goal
from .latency import LatencyMonitor, prometheus_text
from .previews import Frame, PreviewChannel
from .settings import GatewaySettings

log = logging.getLogger(__name__)

VIEWS = {"microscope": tp.CAMERA_PREVIEW, "bscan": tp.BSCAN_PREVIEW}
MAX_PERCEPTIONS = 64
MAX_EVENTS = 100


def _f(x: float | None, nd: int = 6) -> float | None:
    """A float for JSON: NaN/inf become null."""
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _vec(a: Any, nd: int = 6) -> list[float | None] | None:
    if a is None:
        return None
    arr = np.asarray(a, float).ravel()
    if not np.isfinite(arr).any():
        return None
    return [_f(v, nd) for v in arr]


@dataclass
class GoalResult:
    status: int  # the HTTP status this maps to
    accepted: bool
    code: str
    message: str

    def body(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "code": self.code, "message": self.message}


@dataclass
class _ScanInfo:
    geometry: m.ScanGeometry
    width: int
    height: int
    seq: int
    recv_time: float


class GatewayCore:
    def __init__(self, bus: BaseBus, settings: GatewaySettings) -> None:
        self.bus = bus
        self.settings = settings
        self.monitor = LatencyMonitor(settings.latency_window_s, settings.rate_window_s, settings.status_max_age_s)
        self.previews = {view: PreviewChannel(view) for view in VIEWS}
        self._lock = threading.Lock()
        self.detection: tuple[float, m.ToolDetection] | None = None
        self.perceptions: collections.OrderedDict[int, tuple[float, m.BScanPerception]] = collections.OrderedDict()
        self.scan: _ScanInfo | None = None
        self.robot: tuple[float, m.RobotState] | None = None
        self.command: tuple[float, m.RobotCommand] | None = None
        self.task: tuple[float, m.TaskState] | None = None
        self.stop: tuple[float, m.SupervisorStop] | None = None
        self.calibration: tuple[float, m.Calibration] | None = None
        self.trials: collections.deque[tuple[float, m.TrialRecord]] = collections.deque(maxlen=settings.max_trials)
        self.status: dict[str, tuple[float, m.ServiceStatus]] = {}
        self.alive: set[str] = set()
        self.events: collections.deque[dict[str, Any]] = collections.deque(maxlen=MAX_EVENTS)
        self._event_id = 0
        self._zenoh_handles: list[Any] = []
        self._state_cache: tuple[float, str] | None = None
        self._started = False
        self._stop = threading.Event()

    # ------------------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        if self._started:
            return
        self._started = True
        b = self.bus
        for view, topic in VIEWS.items():
            b.subscribe(topic, lambda msg, v=view, t=topic: self._on_preview(t, v, msg))
        b.subscribe(tp.TOOL_DETECTION, self._on_detection)
        b.subscribe(tp.BSCAN_PERCEPTION, self._on_perception)
        b.subscribe(tp.ROBOT_STATE, self._on_robot)
        b.subscribe(tp.ROBOT_COMMAND, self._on_command)
        b.subscribe(tp.TASK_STATE, self._on_task)
        b.subscribe(tp.SUPERVISOR_STOP, self._on_stop)
        b.subscribe(tp.CALIBRATION, self._on_calibration)
        b.subscribe(tp.TRIAL_RECORD, self._on_trial)
        session = getattr(b, "session", None)
        if session is not None:
            self._watch_zenoh(session)

    def _watch_zenoh(self, session: Any) -> None:
        """Service status (``<prefix>/<rig>/*/status``) and liveliness tokens, Zenoh only."""
        import zenoh

        def on_status(sample: Any) -> None:
            try:
                st = m.decode(sample.payload.to_bytes(), m.ServiceStatus)
            except m.DecodeError as exc:
                log.warning("bad service status on %s: %s", sample.key_expr, exc)
                return
            self.on_status(st)

        def on_alive(sample: Any) -> None:
            parts = str(sample.key_expr).split("/")
            if len(parts) != 4:
                return
            with self._lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self.alive.discard(parts[2])
                else:
                    self.alive.add(parts[2])
            self._event("info" if sample.kind != zenoh.SampleKind.DELETE else "warn",
                        f"service {parts[2]} {'left' if sample.kind == zenoh.SampleKind.DELETE else 'is alive'}")

        self._zenoh_handles.append(
            session.declare_subscriber(tp.status_pattern(self.bus.prefix, self.bus.rig), on_status))
        self._zenoh_handles.append(session.liveliness().declare_subscriber(
            tp.liveliness_pattern(self.bus.prefix, self.bus.rig), on_alive, history=True))

    def close(self) -> None:
        self._stop.set()
        for h in self._zenoh_handles:
            try:
                h.undeclare()
            except Exception:
                pass
        self._zenoh_handles.clear()

    # ----------------------------------------------------------------------------- callbacks

    def _now(self) -> float:
        return self.bus.clock.now()

    def _observe(self, topic: tp.Topic, msg: m.Message, **kw: Any) -> float:
        now = self._now()
        with self._lock:
            self.monitor.observe(topic.id, msg.header, now, **kw)
        return now

    def _on_preview(self, topic: tp.Topic, view: str, msg: m.JpegImage) -> None:
        now = self._observe(topic, msg)
        if not msg.jpeg:
            return
        self.previews[view].publish(Frame(msg.jpeg, msg.header.seq, msg.width, msg.height, now))

    def _on_detection(self, msg: m.ToolDetection) -> None:
        now = self._observe(tp.TOOL_DETECTION, msg)
        with self._lock:
            self.detection = (now, msg)

    def _on_perception(self, msg: m.BScanPerception) -> None:
        now = self._observe(tp.BSCAN_PERCEPTION, msg)
        with self._lock:
            self.perceptions[msg.bscan_seq] = (now, msg)
            self.perceptions.move_to_end(msg.bscan_seq)
            while len(self.perceptions) > MAX_PERCEPTIONS:
                self.perceptions.popitem(last=False)
            # The scan line and B-scan size come with each perception (it carries its B-scan's geometry),
            # so the gateway never takes full B-scans: that would double the B-scan traffic to its host.
            g = msg.geometry
            self.scan = _ScanInfo(g, int(g.n_alines), int(g.n_depth), int(msg.bscan_seq), now)

    def _on_robot(self, msg: m.RobotState) -> None:
        now = self._observe(tp.ROBOT_STATE, msg)
        with self._lock:
            self.robot = (now, msg)

    def _on_command(self, msg: m.RobotCommand) -> None:
        now = self._observe(tp.ROBOT_COMMAND, msg, bscan_seq=msg.bscan_seq)
        with self._lock:
            self.command = (now, msg)

    def _on_task(self, msg: m.TaskState) -> None:
        now = self._observe(tp.TASK_STATE, msg)
        with self._lock:
            prev = self.task[1] if self.task else None
            self.task = (now, msg)
        if prev is None or prev.state != msg.state:
            self._event("info", f"workflow: {msg.state}" + (f" (waiting for {msg.waiting_for})" if msg.waiting_for else ""))

    def _on_stop(self, msg: m.SupervisorStop) -> None:
        now = self._observe(tp.SUPERVISOR_STOP, msg)
        with self._lock:
            self.stop = (now, msg)
        self._event("error", f"supervisor stop [{msg.code}]: {msg.message}")

    def _on_calibration(self, msg: m.Calibration) -> None:
        now = self._observe(tp.CALIBRATION, msg)
        with self._lock:
            self.calibration = (now, msg)

    def _on_trial(self, msg: m.TrialRecord) -> None:
        now = self._observe(tp.TRIAL_RECORD, msg)
        with self._lock:
            self.trials.append((now, msg))
        self._event("info", f"trial {msg.trial_id}: {'success' if msg.success else 'failed: ' + msg.failure}")

    def on_status(self, st: m.ServiceStatus) -> None:
        """A service's periodic status (from Zenoh, or injected by tests and in-process runs)."""
        now = self._now()
        with self._lock:
            self.status[st.service] = (now, st)
            self.monitor.observe_status(st, now)

    def _event(self, level: str, text: str) -> None:
        with self._lock:
            now = self._now()
            if self.events and self.events[-1]["text"] == text and now - self.events[-1]["t"] < 1.0:
                return  # the same thing twice at once (e.g. an e-stop sent over two paths)
            self._event_id += 1
            self.events.append({"id": self._event_id, "t": now, "level": level, "text": text})

    # ------------------------------------------------------------------------------ commands

    def estop(self, reason: str = "operator") -> None:
        self.bus.publish(tp.ESTOP, m.EStop(engaged=True, reason=reason[:200]))
        log.warning("E-STOP from the UI (%s)", reason)
        self._event("error", f"E-STOP sent ({reason})")

    def operator(self, action: str, note: str = "") -> None:
        if action not in m.OPERATOR_ACTIONS:
            raise ValueError(f"unknown action {action!r}; one of {', '.join(m.OPERATOR_ACTIONS)}")
        self.bus.publish(tp.OPERATOR, m.OperatorCommand(action=action, note=note[:200]))
        self._event("info", f"operator: {action}")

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

    def perception_for(self, bscan_seq: int | None) -> m.BScanPerception | None:
        with self._lock:
            if bscan_seq is not None and bscan_seq in self.perceptions:
                return self.perceptions[bscan_seq][1]
            if not self.perceptions:
                return None
            return next(reversed(self.perceptions.values()))[1]

    def check_goal(self, view: str, px: list[float], bscan_seq: int | None = None) -> tuple[GoalVerdict, m.BScanPerception | None]:
        w, h = self.image_dims(view)
        if view == "microscope":
            return check_microscope_goal(px, w, h), None
        if view == "bscan":
            p = self.perception_for(bscan_seq)
            return check_bscan_goal(px, p, w, h, self.settings.goal_axis_tolerance_m,
                                    self.settings.goal_min_above_rpe_m), p
        return GoalVerdict(False, "bad_view", f"view must be one of {', '.join(m.GOAL_VIEWS)}"), None

    def submit_goal(self, view: str, px: list[float], bscan_seq: int | None = None) -> GoalResult:
        """Check what the gateway can, then ask the robot's workflow (blocking, up to the timeout)."""
        verdict, perception = self.check_goal(view, px, bscan_seq)
        if not verdict.ok:
            self._event("warn", f"{view} goal refused: {verdict.message}")
            return GoalResult(422, False, verdict.code, verdict.message)
        goal = m.Goal(view=view, px=np.asarray(px, float), bscan_seq=perception.bscan_seq if perception else -1)
        try:
            reply = self.bus.query(tp.GOAL, goal, m.GoalReply, timeout=self.settings.goal_timeout_s)
        except Exception as exc:  # transport failure: same as no reply for the operator
            log.warning("goal query failed: %s", exc)
            reply = None
        if reply is None:
            msg = "robot service not reachable: the goal was not set"
            self._event("error", msg)
            return GoalResult(503, False, "robot_unreachable", msg)
        if not reply.accepted:
            text = reply.message or "the robot refused the goal"
            self._event("warn", f"{view} goal refused by the robot: {text}")
            return GoalResult(409, False, "refused_by_robot", text)
        self._event("info", f"{view} goal set at ({px[0]:.0f}, {px[1]:.0f}) px" + (f": {reply.message}" if reply.message else ""))
        return GoalResult(200, True, "ok", reply.message or "goal set")

    # ------------------------------------------------------------------------------- reading

    def services(self, now: float) -> dict[str, Any]:
        with self._lock:
            alive = set(self.alive)
            status = dict(self.status)
        names = sorted(set(tp.SERVICES) | alive | set(status))
        out: dict[str, Any] = {}
        for name in names:
            t_st = status.get(name)
            age = None if t_st is None else now - t_st[0]
            fresh = age is not None and age <= self.settings.status_max_age_s
            st = t_st[1] if t_st else None
            out[name] = {
                "alive": name in alive or fresh or name == self.bus.service,
                "liveliness": name in alive,
                "status_age_s": _f(age, 3),
                "pid": st.pid if st else None,
                "decode_errors": st.decode_errors if st else 0,
                "info": dict(st.info) if st else {},
            }
        return out

    def models(self) -> dict[str, str]:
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

    def state(self) -> dict[str, Any]:
        """What the UI shows: overlays, workflow, robot, status (JSON-ready)."""
        now = self._now()
        services = self.services(now)
        models = self.models()
        with self._lock:
            det = self.detection
            perc = next(reversed(self.perceptions.values())) if self.perceptions else None
            scan, robot, task, stop, cal = self.scan, self.robot, self.task, self.stop, self.calibration
            trials = list(self.trials)[-50:]
            events = list(self.events)[-30:]
            cmd = self.command
            rates = {view: self.monitor.gateway_hz(topic.id, now) for view, topic in VIEWS.items()}
        mw, mh = self.image_dims("microscope")
        bw, bh = self.image_dims("bscan")
        s: dict[str, Any] = {"type": "state", "t": now, "auth_required": self.settings.auth_required}
        s["views"] = {
            "microscope": {"width": mw, "height": mh, "hz": _f(rates["microscope"], 2)},
            "bscan": {"width": bw, "height": bh, "hz": _f(rates["bscan"], 2)},
        }
        s["tool"] = None if det is None else {
            "visible": det[1].visible, "tip": _vec(det[1].tip_px, 2), "base": _vec(det[1].base_px, 2),
            "confidence": _f(det[1].confidence, 3), "frame_seq": det[1].frame_seq, "age_s": _f(now - det[0], 3),
            "model_version": det[1].model_version,
        }
        s["scan"] = None if scan is None else {
            "x0": _vec(scan.geometry.x0_px, 2), "dx": _vec(scan.geometry.dx_px, 2),
            "tracking": scan.geometry.tracking, "stale": scan.geometry.stale, "seq": scan.seq,
            "aline_spacing_m": scan.geometry.aline_spacing_m, "depth_spacing_m": scan.geometry.depth_spacing_m,
            "age_s": _f(now - scan.recv_time, 3),
        }
        if perc is None:
            s["perception"] = None
        else:
            t_p, p = perc
            valid = np.asarray(p.layer_valid, bool) if len(p.layer_valid) == len(p.ilm_row) else np.ones(len(p.ilm_row), bool)
            ilm = [(_f(v, 1) if ok else None) for v, ok in zip(np.asarray(p.ilm_row, float), valid)]
            rpe = [(_f(v, 1) if ok else None) for v, ok in zip(np.asarray(p.rpe_row, float), valid)]
            s["perception"] = {
                "bscan_seq": p.bscan_seq, "tool_visible": p.tool_visible, "tip": _vec(p.tip_px, 2),
                "base": _vec(p.base_px, 2), "confidence": _f(p.tool_confidence, 3), "ilm": ilm, "rpe": rpe,
                "aline_spacing_m": p.geometry.aline_spacing_m, "depth_spacing_m": p.geometry.depth_spacing_m,
                "model_version": p.model_version, "age_s": _f(now - t_p, 3),
            }
        if task is None:
            s["task"] = None
        else:
            t_t, k = task
            s["task"] = {
                "state": k.state, "waiting_for": k.waiting_for, "message": k.message, "last_stop": k.last_stop,
                "microscope_goal": _vec(k.microscope_goal_px, 2), "bscan_goal": _vec(k.bscan_goal_px, 2),
                "tip_to_ilm_um": _f(k.tip_to_ilm_m * 1e6, 1), "tip_to_goal_um": _f(k.tip_to_goal_m * 1e6, 1),
                "trial_id": k.trial_id, "durations_s": {a: _f(b, 2) for a, b in k.durations_s.items()},
                "age_s": _f(now - t_t, 3),
            }
        if robot is None:
            s["robot"] = None
        else:
            t_r, r = robot
            s["robot"] = {
                "q": _vec(r.q, 7), "tip_m": _vec(r.tip_m, 7), "needle_dir": _vec(r.needle_dir, 4),
                "speed_m_s": _f(float(np.linalg.norm(r.twist[:3])), 7),
                "operating_state": r.operating_state, "mode": r.mode, "estop": r.estop,
                "rcm_error_um": _f(r.rcm_error_m * 1e6, 2), "age_s": _f(now - t_r, 3),
            }
        s["command"] = None if cmd is None else {"mode": cmd[1].mode, "bscan_seq": cmd[1].bscan_seq,
                                                  "supervised": cmd[1].supervised, "age_s": _f(now - cmd[0], 3)}
        s["stop"] = None if stop is None else {"code": stop[1].code, "message": stop[1].message,
                                                "latched": stop[1].latched, "age_s": _f(now - stop[0], 3)}
        s["calibration"] = None if cal is None else {
            "status": cal[1].status, "rms_residual_px": _f(cal[1].rms_residual_px, 3),
            "max_residual_px": _f(cal[1].max_residual_px, 3), "n_points": cal[1].n_points,
            "rig_id": cal[1].rig_id, "created_unix": _f(cal[1].created_unix, 0), "message": cal[1].message,
        }
        s["services"] = services
        s["models"] = models
        s["trials"] = [{"trial_id": r.trial_id, "eye": r.eye, "success": r.success, "failure": r.failure,
                        "metrics": {a: _f(b, 6) for a, b in r.metrics.items()}, "t": t} for t, r in trials]
        s["events"] = events
        return s

    def state_json(self, max_age_s: float = 0.02) -> str:
        """``state()`` as JSON, shared by every client within ``max_age_s``."""
        t = time.monotonic()
        cached = self._state_cache
        if cached is not None and t - cached[0] < max_age_s:
            return cached[1]
        text = json.dumps(self.state(), separators=(",", ":"), allow_nan=False)
        self._state_cache = (t, text)
        return text

    def metrics(self) -> dict[str, Any]:
        now = self._now()
        own = self.bus.status()
        with self._lock:
            self.monitor.observe_status(own, now)
            snap = self.monitor.snapshot(now)
        snap["previews"] = {v: c.totals() for v, c in self.previews.items()}
        return snap

    def prometheus(self) -> str:
        snap = self.metrics()
        alive = self.services(snap["t"])
        extra = [
            ("eyesurg_service_up", "gauge", "1 if the service is alive (liveliness token or fresh status).",
             [({"service": k}, 1.0 if v["alive"] else 0.0) for k, v in alive.items()]),
            ("eyesurg_gateway_preview_frames_total", "counter", "Preview frames sent to / skipped for browsers.",
             [({"view": v, "result": r}, float(t[r])) for v, t in snap["previews"].items() for r in ("sent", "skipped")]
             + [({"view": v, "result": "received"}, float(t["received"])) for v, t in snap["previews"].items()]),
            ("eyesurg_gateway_preview_clients", "gauge", "Browsers connected to each live view.",
             [({"view": v}, float(t["clients"])) for v, t in snap["previews"].items()]),
        ]
        return prometheus_text(snap, extra)
