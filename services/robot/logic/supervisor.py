"""Safety supervisor: the last check on every joint velocity command before it reaches the robot.

Independent of the optimizer: its own limits, its own kinematics-based RCM check, its own pose
history and depth reasoning from the latest layer segmentation.  Called once per control cycle
with the command and a context; returns the command it allows (possibly clamped) and, when it
stops motion, a ``Stop`` with a machine-readable code and a human message.

Rules, in order:

1. E-stop: latches until ``reset()``; nothing moves while latched.
2. Command sanity and watchdog: no command, non-finite values, a command older than
   ``command_timeout_s``, a stale robot state, or an optimizer that has run out of fallback
   steps (``SOLVER_FAILED``).
3. Clamps (not stops): joint velocity limits and tip speed by uniform scaling (direction and so
   the RCM are kept), joint acceleration by limiting the change from the previous output.
4. Joint limits: no motion further past a position limit.
5. RCM: the sclera point's distance from the needle axis may not exceed ``rcm_error_max_m``
   after this command (commands that reduce an existing excess are allowed).
6. Depth guard (only for motion deeper along the OCT beam): needs a fresh B-scan with the tip and
   layers at its column (if the newest lost the tip, the newest that showed it, still within the
   staleness limit, or ``far_stale_s`` while the tip is ``far_clearance_m`` or more above the
   tissue); the tip's depth is the B-scan's, carried forward by the robot's own
   motion since that B-scan's capture and by this command over two cycles; the tip must stay
   ``rpe_margin_m`` above the RPE, no more than ``goal_margin_m`` below the subretinal goal, and
   ``ilm_margin_m`` above the ILM unless the workflow is inserting.
7. Microscope staleness while the workflow servos on detections.

Ages are judged on the control clock from the time of receipt (plus the non-negative latency
estimate), never from sender stamps.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from services.robot.logic.kinematics import Kinematics
from services.robot.logic.settings import SupervisorSettings
from services.robot.logic.types import (
    BScanPerception,
    JointVelocityCommand,
    MicroscopeDetection,
    RobotState,
    Stop,
    StopCode,
)


@dataclass(frozen=True)
class SupervisorContext:
    t: float  # now, on the control clock
    robot: RobotState  # latest measured joint state (``robot.t``: when it was measured/received)
    p_rcm: np.ndarray | None = None
    bscan: BScanPerception | None = None  # latest received
    detection: MicroscopeDetection | None = None  # latest received
    requires_microscope: bool = False  # the workflow is servoing on microscope detections
    allow_below_ilm: bool = False  # inserting (or retracting from) the retina
    subretinal_goal_row: float | None = None  # depth row of the accepted B-scan goal


class PoseHistory:
    """Recent (t, tip position) samples, interpolated at a past time."""

    def __init__(self, horizon_s: float) -> None:
        self.horizon_s = horizon_s
        self._t: deque[float] = deque()
        self._p: deque[np.ndarray] = deque()

    def add(self, t: float, p: np.ndarray) -> None:
        if self._t and t <= self._t[-1]:
            if t == self._t[-1]:
                self._p[-1] = np.asarray(p, float).copy()
            return
        self._t.append(float(t))
        self._p.append(np.asarray(p, float).copy())
        while len(self._t) > 2 and self._t[0] < t - self.horizon_s:
            self._t.popleft()
            self._p.popleft()

    def covers(self, t: float) -> bool:
        """Whether ``t`` lies within the recorded samples (``at`` clamps outside them)."""
        return bool(self._t) and self._t[0] <= t

    def at(self, t: float) -> np.ndarray | None:
        if not self._t:
            return None
        if t <= self._t[0]:
            return self._p[0].copy()
        if t >= self._t[-1]:
            return self._p[-1].copy()
        ts = np.fromiter(self._t, float)
        i = int(np.searchsorted(ts, t))
        t0, t1 = ts[i - 1], ts[i]
        a = (t - t0) / (t1 - t0)
        return (1 - a) * self._p[i - 1] + a * self._p[i]

    def speed(self, window_s: float = 0.06) -> float:
        if len(self._t) < 2:
            return 0.0
        t1 = self._t[-1]
        p0 = self.at(t1 - window_s)
        dt = min(window_s, t1 - self._t[0])
        return 0.0 if dt <= 0 else float(np.linalg.norm(self._p[-1] - p0) / dt)


def data_age(now: float, received_t: float, latency_s: float) -> float:
    return (now - received_t) + max(0.0, latency_s)


class Supervisor:
    def __init__(self, settings: SupervisorSettings | None = None, kinematics: Kinematics | None = None) -> None:
        self.s = settings or SupervisorSettings()
        self.kin = kinematics or Kinematics()
        self.qd_max = np.asarray(self.s.qd_max if self.s.qd_max is not None else self.kin.qd_max, float)
        self.qdd_max = np.asarray(self.s.qdd_max, float)
        self.beam = np.asarray(self.s.beam_direction, float) / np.linalg.norm(self.s.beam_direction)
        self.history = PoseHistory(self.s.history_s)
        self._estop: Stop | None = None
        self._last_out = np.zeros(5)
        self.last_stop: Stop | None = None
        self._last_seen: BScanPerception | None = None  # newest B-scan that showed the tip and the RPE
        self._last_checked: BScanPerception | None = None

    # ---- e-stop ------------------------------------------------------------------------------

    def estop(self, t: float, reason: str = "operator e-stop") -> Stop:
        if self._estop is None:
            self._estop = Stop(StopCode.ESTOP, f"e-stop: {reason}; motion disabled until reset", t, True)
        return self._estop

    def reset(self, t: float) -> bool:
        """Clear a latched e-stop (an explicit operator action); True if one was latched."""
        was = self._estop is not None
        self._estop = None
        self._last_out = np.zeros(5)
        return was

    @property
    def latched(self) -> Stop | None:
        return self._estop

    # ---- the check ---------------------------------------------------------------------------

    def check(
        self, command: JointVelocityCommand | None, ctx: SupervisorContext
    ) -> tuple[JointVelocityCommand, Stop | None]:
        q = np.asarray(ctx.robot.q, float)
        self.history.add(ctx.robot.t, self.kin.tip(q))
        b = ctx.bscan
        if b is not None and b is not self._last_checked:  # once per B-scan, not once per cycle
            self._last_checked = b
            if b.tip_to_rpe_m() is not None:
                self._last_seen = b
        verdict = self._rules(command, ctx, q)
        if isinstance(verdict, Stop):
            self._last_out = np.zeros(5)
            self.last_stop = verdict
            return JointVelocityCommand.zero(ctx.t, "supervisor"), verdict
        self._last_out = verdict.qdot.copy()
        return verdict, None

    def _stop(self, code: StopCode, message: str, t: float) -> Stop:
        return Stop(code, message, t)

    def _rules(
        self, cmd: JointVelocityCommand | None, ctx: SupervisorContext, q: np.ndarray
    ) -> JointVelocityCommand | Stop:
        s, t = self.s, ctx.t
        if self._estop is not None:
            return self._estop
        if cmd is None:
            return self._stop(StopCode.NO_COMMAND, "no motion command received", t)
        qdot = np.asarray(cmd.qdot, float)
        if qdot.shape != (5,) or not np.all(np.isfinite(qdot)):
            return self._stop(StopCode.INVALID_COMMAND, f"invalid joint velocity command {qdot!r}", t)
        age = t - cmd.t
        if age > s.command_timeout_s:
            return self._stop(
                StopCode.COMMAND_TIMEOUT,
                f"last command is {age * 1e3:.0f} ms old (limit {s.command_timeout_s * 1e3:.0f} ms)",
                t,
            )
        if cmd.source == "stop" or cmd.fallback_steps > s.max_fallback_steps:
            return self._stop(
                StopCode.SOLVER_FAILED, f"trajectory optimizer failed for {cmd.fallback_steps} cycles; holding", t
            )
        r_age = t - ctx.robot.t
        if r_age > s.robot_state_timeout_s:
            return self._stop(
                StopCode.ROBOT_STATE_STALE,
                f"robot state is {r_age * 1e3:.0f} ms old (limit {s.robot_state_timeout_s * 1e3:.0f} ms)",
                t,
            )

        clamps: list[str] = []
        ratio = float(np.max(np.abs(qdot) / self.qd_max))
        if ratio > 1.0:
            qdot = qdot / ratio
            clamps.append("joint_velocity")
        v = self.kin.tip_velocity(q, qdot)
        speed = float(np.linalg.norm(v))
        if speed > s.tip_speed_max_m_s:
            qdot = qdot * (s.tip_speed_max_m_s / speed)
            clamps.append("tip_speed")
        dq = qdot - self._last_out
        a_ratio = float(np.max(np.abs(dq) / (self.qdd_max * s.dt)))
        if a_ratio > 1.0:
            qdot = self._last_out + dq / a_ratio
            clamps.append("acceleration")
        v = self.kin.tip_velocity(q, qdot)

        bad = self.kin.limit_violations(q, qdot, s.dt)
        if bad:
            names = ", ".join(f"joint {i}" for i in bad)
            return self._stop(StopCode.JOINT_LIMIT, f"command would pass the position limit of {names}", t)

        if ctx.p_rcm is not None:
            e_now = self.kin.rcm_error(q, ctx.p_rcm)
            e_next = self.kin.rcm_error(q + s.dt * qdot, ctx.p_rcm)
            if e_next > s.rcm_error_max_m and e_next >= e_now - 1e-9:
                return self._stop(
                    StopCode.RCM_ERROR,
                    f"RCM error {e_next * 1e6:.1f} µm would exceed the {s.rcm_error_max_m * 1e6:.0f} µm bound",
                    t,
                )

        deeper = float(np.dot(v, self.beam))
        if deeper > s.deeper_speed_eps_m_s:
            depth_stop = self._depth_guard(ctx, q, deeper)
            if depth_stop is not None:
                return depth_stop

        if ctx.requires_microscope and np.any(qdot != 0):
            det = ctx.detection
            if det is None:
                return self._stop(StopCode.STALE_DETECTION, "visual servoing without any microscope detection", t)
            d_age = data_age(t, det.received_t, det.latency_s)
            if d_age > s.detection_stale_s:
                return self._stop(
                    StopCode.STALE_DETECTION,
                    f"microscope detection is {d_age * 1e3:.0f} ms old (limit {s.detection_stale_s * 1e3:.0f} ms)",
                    t,
                )

        return JointVelocityCommand(cmd.t, qdot, cmd.source, cmd.fallback_steps, self.kin.twist(q, qdot), tuple(clamps))

    def _why_not_far(
        self, b: BScanPerception, nearest: float | None, ahead: float, age: float, inserting: bool
    ) -> str | None:
        """Why a stale B-scan does not license moving deeper far from tissue, or None if it does."""
        s = self.s
        if nearest is None:
            return f"no {'RPE' if inserting else 'ILM'} under the tip in it"
        if not self.history.covers(b.capture_t):
            return "the motion since its capture is not known"
        if age > min(s.far_stale_s, s.history_s):
            return f"older than the far-from-tissue limit {min(s.far_stale_s, s.history_s) * 1e3:.0f} ms"
        if nearest - ahead < s.far_clearance_m:
            return (
                f"tip {(nearest - ahead) * 1e6:.0f} µm above the {'RPE' if inserting else 'ILM'}, "
                f"closer than {s.far_clearance_m * 1e6:.0f} µm"
            )
        return None

    def _depth_guard(self, ctx: SupervisorContext, q: np.ndarray, deeper: float) -> Stop | None:
        s, t, b = self.s, ctx.t, ctx.bscan
        if b is None:
            return self._stop(StopCode.STALE_BSCAN, "moving deeper without any B-scan", t)
        if b.tip_to_rpe_m() is None and self._last_seen is not None:
            # The newest B-scan lost the tip (e.g. the needle moved out of the scan plane faster than
            # tracking followed): judge depth from the newest one that showed it, if that is fresh.
            b = self._last_seen
        age = data_age(t, b.received_t, b.latency_s)
        to_rpe = b.tip_to_rpe_m()
        p_now = self.kin.tip(q)
        p_cap = self.history.at(b.capture_t)
        moved = float(np.dot(p_now - p_cap, self.beam)) if p_cap is not None else 0.0
        ahead = moved + deeper * 2.0 * s.dt
        if age > s.bscan_stale_s:
            # The nearest tissue: the RPE while inserting, else the ILM (without it, not far).
            nearest = to_rpe if ctx.allow_below_ilm else b.tip_to_ilm_m()
            why_near = self._why_not_far(b, nearest, ahead, age, ctx.allow_below_ilm)
            if why_near is not None:
                return self._stop(
                    StopCode.STALE_BSCAN,
                    f"moving deeper on a B-scan {age * 1e3:.0f} ms old (limit {s.bscan_stale_s * 1e3:.0f} ms; "
                    f"{why_near})",
                    t,
                )
        if to_rpe is None:
            return self._stop(StopCode.STALE_BSCAN, "moving deeper without the tip and the RPE in the latest B-scan", t)
        if to_rpe - ahead < s.rpe_margin_m:
            return self._stop(
                StopCode.DEPTH_RPE,
                f"tip would be {(to_rpe - ahead) * 1e6:.0f} µm above the RPE (minimum {s.rpe_margin_m * 1e6:.0f} µm)",
                t,
            )
        if ctx.subretinal_goal_row is not None and b.tip_px is not None:
            to_goal = (ctx.subretinal_goal_row - b.tip_px[1]) * b.geometry.depth_spacing_m
            if to_goal - ahead < -s.goal_margin_m:
                return self._stop(
                    StopCode.DEPTH_GOAL,
                    f"tip would be {(ahead - to_goal) * 1e6:.0f} µm below the subretinal goal (maximum {s.goal_margin_m * 1e6:.0f} µm)",
                    t,
                )
        if not ctx.allow_below_ilm:
            to_ilm = b.tip_to_ilm_m()
            if to_ilm is None:
                return self._stop(
                    StopCode.STALE_BSCAN, "moving deeper without the ILM below the tip in the latest B-scan", t
                )
            if to_ilm - ahead < s.ilm_margin_m:
                return self._stop(
                    StopCode.DEPTH_ILM,
                    f"tip would be {(to_ilm - ahead) * 1e6:.0f} µm above the ILM (minimum {s.ilm_margin_m * 1e6:.0f} µm) while not inserting",
                    t,
                )
        return None
