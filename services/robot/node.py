"""The robot node: bus messages in, one supervised control cycle, driver command and state out.

It converts bus messages into the logic's plain types (``services.robot.logic.types``), runs
``AutonomyLoop`` (workflow -> MPC -> supervisor) and sends the supervised joint velocities to the
driver.  Freshness is judged by the time each message *arrived here* (the bus's receive stamp on
this host's clock), never by the sender's clock.  The same node runs in the Zenoh service (a loop
at the control rate) and in the lockstep runtime (called by the scheduler).

Operator commands and goal queries may arrive on transport threads; everything that touches the
loop holds one lock.  An e-stop does not wait for it: the moment the e-stop arrives the driver is
told to hold and a zero joint velocity command goes on the bus, under a second lock that only
guards the driver and the motion messages (held for a driver call and two publications, never for
a control step's solve); the loop then latches it.  A control step computed before the latch sends
zero as well.  Operator commands come as messages (the trials harness) or as queries (the gateway),
which are answered whether the command was taken and why not.
"""

from __future__ import annotations

import logging
import math
import threading
from typing import Any

import numpy as np

from services.robot.logic import types as lt
from services.robot.logic.kinematics import Kinematics
from services.robot.logic.loop import AssistedLoop, AutonomyLoop, LoopOutput
from services.robot.logic.settings import RobotSettings
from shared import messages as m
from shared import topics as tp
from shared import zoom
from shared.bus import BaseBus
from shared.devices import RobotDriver
from shared.goals import tool_points, usable_layers

log = logging.getLogger(__name__)

_ACTIONS = {
    "confirm_entry": lt.CommandKind.CONFIRM_ENTRY,
    "start": lt.CommandKind.START,
    "pause": lt.CommandKind.PAUSE,
    "resume": lt.CommandKind.RESUME,
    "abort": lt.CommandKind.ABORT,
    "retract": lt.CommandKind.RETRACT,
    "reset": lt.CommandKind.RESET,
    "new_trial": lt.CommandKind.NEW_TRIAL,
}


def _recv_time(msg: m.Message, service: str, topic: tp.Topic, fallback: float) -> float:
    t = msg.header.stamp_time(f"{service}:{topic.name}:recv")
    return fallback if t is None else t


def _latency(msg: m.Message, received: float) -> float:
    # Capture time comes from another host's clock: it may only make data look older.
    return max(0.0, received - msg.header.capture_time) if msg.header.capture_time > 0 else 0.0


MAX_IMAGE_PX = 16384
MAX_ALINES = 8192


def _inside(px: np.ndarray, width: float, height: float) -> bool:
    return bool(np.isfinite(px).all() and 0.0 <= px[0] < width and 0.0 <= px[1] < height)


def to_detection(msg: m.ToolDetection, received: float) -> lt.MicroscopeDetection:
    """The controller's view of a detection; anything impossible arrives as 'needle not visible'."""
    w, h = int(msg.image_width), int(msg.image_height)
    sane = 0 < w <= MAX_IMAGE_PX and 0 < h <= MAX_IMAGE_PX and 0.0 <= msg.confidence <= 1.0
    visible = bool(msg.visible and sane and _inside(msg.tip_px, w, h) and np.isfinite(msg.base_px).all())
    base_seen = bool(sane and _inside(msg.base_px, w, h) and 0.0 <= msg.base_confidence <= 1.0)
    return lt.MicroscopeDetection(
        received_t=received,
        tip_px=(float(msg.tip_px[0]), float(msg.tip_px[1])) if visible else None,
        base_px=(float(msg.base_px[0]), float(msg.base_px[1])) if visible else None,
        confidence=float(msg.confidence) if visible else 0.0,
        latency_s=_latency(msg, received),
        image_size=(w, h) if sane else (640, 480),
        magnification=float(msg.magnification) if zoom.known(msg.magnification) else 0.0,
        estimated=bool(msg.tip_estimated) and visible,
        base_confidence=float(msg.base_confidence) if base_seen else 0.0,
        zoom_centre_px=_zoom_centre(msg, w, h) if sane else None,
    )


def _zoom_centre(msg: m.ToolDetection, w: int, h: int) -> tuple[float, float] | None:
    """The measured zoom centre when it is one (two finite values inside the image)."""
    if len(msg.zoom_centre_px) != 2:
        return None
    c = zoom.centre(msg.zoom_centre_px, w, h)
    return (float(c[0]), float(c[1])) if np.allclose(c, msg.zoom_centre_px) else None


def geometry_ok(g: m.ScanGeometry) -> bool:
    spacings = np.array([g.aline_spacing_m, g.depth_spacing_m])
    return bool(
        1 <= g.n_alines <= MAX_ALINES
        and 1 <= g.n_depth <= MAX_IMAGE_PX
        and np.isfinite(spacings).all()
        and (spacings > 0).all()
        and (spacings < 1e-3).all()
    )


def to_bscan(msg: m.BScanPerception, received: float) -> lt.BScanPerception | None:
    """The controller's view of one B-scan's perception, or None when its geometry is impossible.

    Layers are valid only where 0 <= ILM < RPE < depth; the tip only inside the B-scan (``shared.goals``:
    the gateway reads a perception the same way when it checks a goal).
    """
    g = msg.geometry
    if not geometry_ok(g):
        return None
    n, depth = int(g.n_alines), int(g.n_depth)
    ilm, rpe, valid = usable_layers(msg.ilm_row, msg.rpe_row, msg.layer_valid, n, depth)
    points = tool_points(msg.tip_px, msg.base_px, msg.tool_visible, msg.tool_confidence, n, depth)
    return lt.BScanPerception(
        received_t=received,
        tip_px=points[0] if points is not None else None,
        base_px=points[1] if points is not None else None,
        confidence=float(msg.tool_confidence) if points is not None else 0.0,
        ilm_row=ilm,
        rpe_row=rpe,
        layer_valid=valid,
        geometry=lt.BScanGeometry(
            g.aline_spacing_m,
            g.depth_spacing_m,
            n,
            depth,
            x0_px=(float(g.x0_px[0]), float(g.x0_px[1])),
            dx_px=(float(g.dx_px[0]), float(g.dx_px[1])),
        ),
        latency_s=_latency(msg, received),
    )


def robot_state_message(
    kin: Kinematics, robot: lt.RobotState, operating_state: str, mode: str, p_rcm: np.ndarray | None, estop: bool
) -> m.RobotState:
    """The ``ROBOT_STATE`` message for a measured joint state (tip, needle axis, twist, RCM error)."""
    qd = robot.qd if robot.qd is not None else np.zeros(5)
    return m.RobotState(
        q=robot.q,
        qd=qd,
        tip_m=np.asarray(kin.tip(robot.q), float),
        needle_dir=np.asarray(kin.needle_direction(robot.q), float),
        twist=kin.twist(robot.q, qd),
        operating_state=operating_state,
        mode=mode,
        rcm_m=np.asarray(p_rcm, float) if p_rcm is not None else np.full(3, np.nan),
        rcm_error_m=kin.rcm_error(robot.q, p_rcm) if p_rcm is not None else math.nan,
        estop=estop,
    )


class RobotNodeBase:
    """The bus shape every robot-side node shares: what it subscribes to, what it publishes and how it
    turns the latest perception messages into the logic's types.  ``RobotNode`` (the autonomous
    workflow) and ``AssistedNode`` (the robot-assisted baseline) differ only in the loop they run and
    in how they answer operators, so the lockstep runtime and the trials harness can swap them."""

    loop: AutonomyLoop | AssistedLoop  # set by each subclass's _make_loop

    def __init__(
        self,
        bus: BaseBus,
        driver: RobotDriver,
        settings: RobotSettings | None = None,
        kinematics: Kinematics | None = None,
        *,
        task_period_s: float = 0.1,
        entry_offset_m: float | None = None,
    ) -> None:
        self.bus = bus
        self.driver = driver
        self.settings = settings or RobotSettings()
        self.kin = kinematics or Kinematics()
        self.lock = threading.RLock()
        self._drive_lock = threading.Lock()  # the driver and the motion messages: never held for long
        self._estops_seen = 0  # e-stops received; of them, latched by the loop:
        self._estops_applied = 0
        self.last_output: LoopOutput | None = None
        self._make_loop()
        self.task_period_s = task_period_s
        # Where the sclera entry point lies on the shaft, behind the tip, when the operator confirms
        # entry (None: the workflow setting, 10 mm as the twin's rig has it; a lab sets its own).
        self.entry_offset_m = self.settings.workflow.entry_offset_m if entry_offset_m is None else entry_offset_m
        self._last_task_t = -math.inf
        self._last_stop: lt.Stop | None = None
        self._last_stop_text = ""
        self._last_bscan_msg: m.BScanPerception | None = None
        self._last_tool_msg: m.ToolDetection | None = None
        self._volume_seq = 0
        self.tool_sub = bus.subscribe(tp.TOOL_DETECTION)
        self.bscan_sub = bus.subscribe(tp.BSCAN_PERCEPTION)
        self.state_pub = bus.publisher(tp.ROBOT_STATE)
        self.cmd_pub = bus.publisher(tp.ROBOT_COMMAND)
        self.task_pub = bus.publisher(tp.TASK_STATE)
        self.stop_pub = bus.publisher(tp.SUPERVISOR_STOP)
        self.volume_pub = bus.publisher(tp.VOLUME_REQUEST)
        bus.subscribe(tp.ESTOP, self._on_estop)
        bus.subscribe(tp.OPERATOR, self._on_operator)
        bus.queryable(tp.OPERATOR, self._on_operator_query)
        bus.queryable(tp.GOAL, self._on_goal)
        self.driver.enable()

    # ---- what a node defines -----------------------------------------------------------------

    def _make_loop(self) -> None:
        raise NotImplementedError

    def _apply_operator(self, msg: m.OperatorCommand) -> lt.CommandReply:
        raise NotImplementedError

    def _on_estop(self, msg: m.EStop) -> None:
        raise NotImplementedError

    def _on_goal(self, goal: m.Goal) -> m.GoalReply:
        raise NotImplementedError

    def _publish_task(self, force: bool = False, message: str | None = None) -> None:
        raise NotImplementedError

    # ---- shared pieces -----------------------------------------------------------------------

    def _on_operator(self, msg: m.OperatorCommand) -> None:
        """A published operator command (the trials harness, the lockstep runtime): applied, no one to answer."""
        self._apply_operator(msg)

    def _on_operator_query(self, msg: m.OperatorCommand) -> m.GoalReply:
        """An operator command sent as a query (the gateway): applied, and answered taken or refused and why."""
        reply = self._apply_operator(msg)
        return m.GoalReply(accepted=reply.accepted, message=reply.message)

    def _read_inputs(self, now: float) -> tuple[lt.MicroscopeDetection | None, lt.BScanPerception | None]:
        """The newest detection and B-scan perception since the last cycle, as the logic's types."""
        det = bsc = None
        tool_msg = self.tool_sub.latest()
        if tool_msg is not None:
            det = to_detection(tool_msg, _recv_time(tool_msg, self.bus.service, tp.TOOL_DETECTION, now))
            self._last_tool_msg = tool_msg
        bscan_msg = self.bscan_sub.latest()
        if bscan_msg is not None:
            bsc = to_bscan(bscan_msg, _recv_time(bscan_msg, self.bus.service, tp.BSCAN_PERCEPTION, now))
            if bsc is not None:  # an impossible scan geometry counts as no new B-scan
                self._last_bscan_msg = bscan_msg
        return det, bsc

    def _halt(self, estop: m.EStop) -> int:
        """Hold the driver and put a zero command on the bus now, ahead of the control cycle; this e-stop's number.
        The command carries the e-stop's stamps (its way here), as a step's command carries its perception's."""
        with self._drive_lock:
            self._estops_seen += 1
            self.driver.hold()
            header = estop.header.derived("robot", 0)
            header.stamp("robot:command", self.bus.clock.now())
            self.cmd_pub.put(m.RobotCommand(header=header, qd=np.zeros(5), mode="hold"))
            return self._estops_seen

    def _halt_latched(self, n: int) -> None:
        """The loop latched e-stop number ``n``: from now on its own commands are zero."""
        with self._drive_lock:
            self._estops_applied = max(self._estops_applied, n)

    def _measure(self, now: float) -> lt.RobotState:
        with self._drive_lock:
            js = self.driver.measured_js()
        return lt.RobotState(now, np.asarray(js.position, float).copy(), np.asarray(js.velocity, float).copy())

    def _drive(self, out: LoopOutput, robot: lt.RobotState, seen: int, mode: str, p_rcm: np.ndarray | None) -> None:
        """Send a step's command to the driver and the bus, then the robot state and any new supervisor stop.  The
        command is zero if an e-stop came since the step began (``seen``: the e-stops received then) or is not
        latched yet.  The messages are built before the driver lock is taken: the e-stop never waits for them."""
        cmd = self._command_message(out, mode)
        state = robot_state_message(
            self.kin, robot, out.operating_state.value, mode, p_rcm, self.loop.supervisor.latched is not None
        )
        with self._drive_lock:
            halted = seen != self._estops_seen or self._estops_applied != self._estops_seen
            cmd.qd = np.zeros(5) if halted else np.asarray(out.command.qdot, float)
            self.driver.servo_jv(cmd.qd)
            cmd.header.stamp("robot:command", self.bus.clock.now())
            self.cmd_pub.put(cmd)
        self.state_pub.put(state)
        if out.stop is not None and (self._last_stop is None or out.stop.code != self._last_stop.code):
            self._last_stop_text = f"{out.stop.code.value}: {out.stop.message}"
            if out.mpc is not None and out.stop.code is lt.StopCode.SOLVER_FAILED:
                # Why the optimizer gave no plan (late against the cycle's time limit, or not solved).
                log.warning(
                    "%s: last solve %s, %.1f ms, %d iterations",
                    self._last_stop_text,
                    out.mpc.status,
                    out.mpc.solve_time_s * 1e3,
                    out.mpc.iterations,
                )
            self.stop_pub.put(
                m.SupervisorStop(code=out.stop.code.value, message=out.stop.message, latched=out.stop.latched)
            )
        self._last_stop = out.stop

    def _command_message(self, out: LoopOutput, mode: str) -> m.RobotCommand:
        """A step's command message, stamped with the perception it used (its velocity is filled in when sent)."""
        src = self._last_bscan_msg or self._last_tool_msg
        return m.RobotCommand(
            header=src.header.derived("robot", 0) if src is not None else m.Header(),
            mode=mode,
            bscan_seq=self._last_bscan_msg.bscan_seq if self._last_bscan_msg else -1,
            frame_seq=self._last_tool_msg.frame_seq if self._last_tool_msg else -1,
            solve_time_s=float(out.mpc.solve_time_s) if out.mpc else 0.0,
        )

    def _request_volume(self, prefix: str = "v") -> None:
        self._volume_seq += 1
        self.volume_pub.put(m.VolumeRequest(request_id=f"{prefix}{self._volume_seq}"))

    def close(self) -> None:
        try:
            self.driver.hold()
        finally:
            self.driver.close()


class RobotNode(RobotNodeBase):
    """The autonomous workflow (``AutonomyLoop``: workflow -> MPC -> supervisor) on the bus."""

    loop: AutonomyLoop

    def _make_loop(self) -> None:
        self.loop = AutonomyLoop(self.settings, self.kin)

    # ---- inputs from transport threads -------------------------------------------------------

    def _apply_operator(self, msg: m.OperatorCommand) -> lt.CommandReply:
        kind = _ACTIONS.get(msg.action)
        if kind is None:
            log.warning("unknown operator action %r ignored", msg.action)
            text = f"unknown command {msg.action!r} ignored"
            self._publish_task(force=True, message=text)
            return lt.CommandReply(False, text)
        cmd = lt.OperatorCommand(
            kind,
            self.bus.clock.now(),
            note=msg.note,
            shaft_offset_m=self.entry_offset_m if kind is lt.CommandKind.CONFIRM_ENTRY else 0.0,
        )
        with self.lock:
            reply = self.loop.handle(cmd)
        self._publish_task(force=True, message=reply.message)
        return reply

    def _on_estop(self, msg: m.EStop) -> None:
        if not msg.engaged:
            return  # releasing is an explicit, token-protected 'reset' operator command
        n = self._halt(msg)
        with self.lock:
            self.loop.handle(lt.OperatorCommand(lt.CommandKind.ESTOP, self.bus.clock.now(), note=msg.reason))
        self._halt_latched(n)
        self._publish_task(force=True)

    def _on_goal(self, goal: m.Goal) -> m.GoalReply:
        if goal.view not in m.GOAL_VIEWS:
            return m.GoalReply(accepted=False, message=f"unknown view {goal.view!r}")
        kind = lt.CommandKind.MICROSCOPE_GOAL if goal.view == "microscope" else lt.CommandKind.BSCAN_GOAL
        cmd = lt.OperatorCommand(kind, self.bus.clock.now(), px=(float(goal.px[0]), float(goal.px[1])))
        with self.lock:
            reply = self.loop.handle(cmd)
        self._publish_task(force=True, message=reply.message)
        return m.GoalReply(accepted=reply.accepted, message=reply.message)

    def command(self, action: str, note: str = "") -> lt.CommandReply:
        """Apply an operator action directly (lockstep harness, tests)."""
        kind = _ACTIONS[action]
        off = self.entry_offset_m if kind is lt.CommandKind.CONFIRM_ENTRY else 0.0
        with self.lock:
            return self.loop.handle(lt.OperatorCommand(kind, self.bus.clock.now(), note=note, shaft_offset_m=off))

    # ---- the control cycle -------------------------------------------------------------------

    def control_step(self) -> LoopOutput:
        now = self.bus.clock.now()
        det, bsc = self._read_inputs(now)
        with self.lock:
            seen = self._estops_seen
            robot = self._measure(now)
            out = self.loop.step(now, robot, det, bsc)
        wf = out.workflow
        self._drive(out, robot, seen, wf.target.mode.value if wf else "hold", wf.p_rcm if wf is not None else None)
        self.last_output = out
        self._publish(out)
        return out

    # ---- outputs -----------------------------------------------------------------------------

    def _publish(self, out: LoopOutput) -> None:
        wf = out.workflow
        if wf is not None:
            for ev in wf.events:
                if ev.kind == "volume_request":
                    self._request_volume()
        changed = wf is not None and any(ev.kind == "state" for ev in wf.events)
        self._publish_task(force=changed)

    def _publish_task(self, force: bool = False, message: str | None = None) -> None:
        now = self.bus.clock.now()
        if not force and now - self._last_task_t < self.task_period_s:
            return
        self._last_task_t = now
        with self.lock:
            wf = self.loop.workflow.output() if self.last_output is not None else None
        if wf is None:
            self.task_pub.put(m.TaskState(state=self.loop.workflow.state.value, message=message or ""))
            return

        def arr2(x: Any) -> np.ndarray:
            return np.asarray(x, float) if x is not None else np.full(2, np.nan)

        def num(x: float | None) -> float:
            return float(x) if x is not None else math.nan

        self.task_pub.put(
            m.TaskState(
                state=wf.state.value,
                waiting_for=wf.waiting_for,
                message=message or wf.message,
                last_stop=self._last_stop_text,
                microscope_goal_px=arr2(wf.microscope_goal_px),
                bscan_goal_px=arr2(wf.bscan_goal_px),
                tip_to_ilm_m=num(wf.tip_to_ilm_m),
                tip_to_goal_m=num(wf.tip_to_goal_m),
                durations_s={k: float(v) for k, v in wf.durations_s.items()},
                recoveries={k: int(v) for k, v in wf.recoveries.items()},
            )
        )
