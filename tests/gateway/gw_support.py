"""Helpers for the gateway tests: JPEG frames, B-scan perceptions, test-side services."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from services.gateway.app import create_app
from services.gateway.settings import GatewaySettings
from shared import messages as m
from shared import topics as tp
from shared.bus import LocalBus, LocalHub


def until(fn, timeout: float = 5.0, period: float = 0.01):
    """Poll ``fn`` until it returns something truthy (or the timeout passes); return its value."""
    import time

    deadline = time.monotonic() + timeout
    while True:
        v = fn()
        if v or time.monotonic() > deadline:
            return v
        time.sleep(period)


def jpeg_bytes(w: int = 64, h: int = 48, value: int = 128) -> bytes:
    import cv2

    img = np.full((h, w, 3), value, np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def perception(
    n: int = 512,
    ilm: float = 300.0,
    rpe: float = 500.0,
    tip=(200.0, 250.0),
    base=(100.0, 150.0),
    visible: bool = True,
    bscan_seq: int = 7,
) -> m.BScanPerception:
    p = m.BScanPerception(
        tip_px=np.array(tip),
        base_px=np.array(base),
        tool_visible=visible,
        tool_confidence=0.9,
        ilm_row=np.full(n, ilm, np.float32),
        rpe_row=np.full(n, rpe, np.float32),
        layer_valid=np.ones(n, bool),
        bscan_seq=bscan_seq,
        model_version="bscan-test-1",
    )
    # Isotropic pixels make the axis geometry easy to reason about in tests.
    p.geometry.aline_spacing_m = 2.6e-6
    p.geometry.depth_spacing_m = 2.6e-6
    p.geometry.n_alines = n
    p.geometry.n_depth = 1024
    return p


class Commands:
    """The operator commands a test-side robot was asked to apply (as queries), and its answer."""

    def __init__(self) -> None:
        import queue

        self.received: queue.Queue[m.OperatorCommand] = queue.Queue()
        self.reply = m.GoalReply(accepted=True, message="done")

    def handle(self, cmd: m.OperatorCommand) -> m.GoalReply:
        self.received.put(cmd)
        return self.reply

    def recv(self, timeout: float) -> m.OperatorCommand | None:
        import queue

        try:
            return self.received.get(timeout=timeout)
        except queue.Empty:
            return None


class Rig:
    """Test-side services on the same LocalHub as the gateway."""

    def __init__(self, hub: LocalHub) -> None:
        self.hub = hub
        self.camera = LocalBus("camera", hub)
        self.oct = LocalBus("oct", hub)
        self.inference = LocalBus("inference", hub)
        self.robot = LocalBus("robot", hub)
        self.trials = LocalBus("trials", hub)
        self.goal_replies: list[m.Goal] = []
        self.reply = m.GoalReply(accepted=True, message="goal set")
        self.operator = Commands()
        self.robot.queryable(tp.OPERATOR, self.operator.handle)
        self.estop = self.robot.subscribe(tp.ESTOP)

    def serve_goals(self) -> None:
        def handler(goal: m.Goal) -> m.GoalReply:
            self.goal_replies.append(goal)
            return self.reply

        self.robot.queryable(tp.GOAL, handler)

    def detection(self, w: int = 640, h: int = 480) -> None:
        self.inference.publish(
            tp.TOOL_DETECTION,
            m.ToolDetection(
                tip_px=np.array([320.0, 240.0]),
                base_px=np.array([420.0, 140.0]),
                visible=True,
                confidence=0.95,
                image_width=w,
                image_height=h,
                model_version="micro-test-1",
            ),
        )

    def bscan(self, w: int = 512, h: int = 1024) -> None:
        """A B-scan as the operator sees it: its preview (the gateway never takes full B-scans)."""
        import cv2

        ok, jpg = cv2.imencode(".jpg", np.zeros((h // 4, w // 4), np.uint8))
        self.oct.publish(tp.BSCAN_PREVIEW, m.JpegImage(view="bscan", jpeg=jpg.tobytes(), width=w, height=h))


def make_client(hub: LocalHub, **settings) -> TestClient:
    s = GatewaySettings(**settings)
    app = create_app(s, bus=LocalBus("gateway", hub))
    return TestClient(app, base_url="http://127.0.0.1:8000")
