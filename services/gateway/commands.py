"""What the operator sends: e-stop, workflow actions, goals.

The e-stop is published on the bus, at once and unconditionally.  A workflow action is sent as a
query on the operator key: the robot applies it and replies whether it took it, and why not.  A
goal is first checked against what the gateway knows (``goals``: the workflow state takes a goal in
that view; inside the image, between the layers, on the needle axis), then sent as a query: the
robot's workflow decides and replies.  Each outcome goes to the event log.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.bus import BaseBus

from .goals import GoalVerdict, check_bscan_goal, check_microscope_goal, check_phase
from .settings import GatewaySettings
from .state_cache import StateCache

log = logging.getLogger(__name__)


@dataclass
class GoalResult:
    status: int  # the HTTP status this maps to
    accepted: bool
    code: str
    message: str

    def body(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "code": self.code, "message": self.message}


@dataclass
class CommandResult:
    """The robot's answer to a workflow action, as the HTTP status it maps to."""

    status: int  # 200 taken, 409 refused by the robot, 503 no reply
    action: str
    accepted: bool
    code: str
    message: str

    def body(self) -> dict[str, Any]:
        return {
            "ok": self.accepted,
            "accepted": self.accepted,
            "action": self.action,
            "code": self.code,
            "message": self.message,
        }


class CommandSender:
    def __init__(self, bus: BaseBus, cache: StateCache, settings: GatewaySettings) -> None:
        self.bus = bus
        self.cache = cache
        self.settings = settings

    def estop(self, reason: str = "operator") -> None:
        self.bus.publish(tp.ESTOP, m.EStop(engaged=True, reason=reason[:200]))
        log.warning("E-STOP from the UI (%s)", reason)
        self.cache.event("error", f"E-STOP sent ({reason})")

    def operator(self, action: str, note: str = "") -> CommandResult:
        """Ask the robot to apply ``action`` (blocking, up to the timeout): taken, refused and why, or no reply."""
        if action not in m.OPERATOR_ACTIONS:
            raise ValueError(f"unknown action {action!r}; one of {', '.join(m.OPERATOR_ACTIONS)}")
        cmd = m.OperatorCommand(action=action, note=note[:200])
        try:
            reply = self.bus.query(tp.OPERATOR, cmd, m.GoalReply, timeout=self.settings.goal_timeout_s)
        except Exception as exc:  # transport failure: same as no reply for the operator
            log.warning("operator query failed: %s", exc)
            reply = None
        if reply is None:
            msg = f"robot service not reachable: '{action}' was not confirmed"
            self.cache.event("error", msg)
            return CommandResult(503, action, False, "robot_unreachable", msg)
        if not reply.accepted:
            msg = f"{action} refused by the robot: {reply.message or 'no reason given'}"
            self.cache.event("warn", f"operator: {msg}")
            return CommandResult(409, action, False, "refused_by_robot", msg)
        msg = f"{action}: {reply.message}" if reply.message else f"{action} done"
        self.cache.event("info", f"operator: {msg}")
        return CommandResult(200, action, True, "ok", msg)

    def check_goal(
        self, view: str, px: list[float], bscan_seq: int | None = None
    ) -> tuple[GoalVerdict, m.BScanPerception | None]:
        """The gateway's verdict on a goal, and the B-scan perception it was checked against."""
        if view in m.GOAL_VIEWS:
            phase = check_phase(view, self.cache.task_state())
            if not phase.ok:
                return phase, None
        w, h = self.cache.image_dims(view)
        if view == "microscope":
            return check_microscope_goal(px, w, h), None
        if view == "bscan":
            p = self.cache.perception_for(bscan_seq)
            return check_bscan_goal(px, p, w, h), p
        return GoalVerdict(False, "bad_view", f"view must be one of {', '.join(m.GOAL_VIEWS)}"), None

    def submit_goal(self, view: str, px: list[float], bscan_seq: int | None = None) -> GoalResult:
        """Check what the gateway can, then ask the robot's workflow (blocking, up to the timeout)."""
        event = self.cache.event
        verdict, perception = self.check_goal(view, px, bscan_seq)
        if not verdict.ok:
            event("warn", f"{view} goal refused: {verdict.message}")
            return GoalResult(409 if verdict.code == "wrong_phase" else 422, False, verdict.code, verdict.message)
        goal = m.Goal(view=view, px=np.asarray(px, float), bscan_seq=perception.bscan_seq if perception else -1)
        try:
            reply = self.bus.query(tp.GOAL, goal, m.GoalReply, timeout=self.settings.goal_timeout_s)
        except Exception as exc:  # transport failure: same as no reply for the operator
            log.warning("goal query failed: %s", exc)
            reply = None
        if reply is None:
            msg = "robot service not reachable: the goal was not set"
            event("error", msg)
            return GoalResult(503, False, "robot_unreachable", msg)
        if not reply.accepted:
            text = reply.message or "the robot refused the goal"
            event("warn", f"{view} goal refused by the robot: {text}")
            return GoalResult(409, False, "refused_by_robot", text)
        event(
            "info",
            f"{view} goal set at ({px[0]:.0f}, {px[1]:.0f}) px" + (f": {reply.message}" if reply.message else ""),
        )
        return GoalResult(200, True, "ok", reply.message or "goal set")
