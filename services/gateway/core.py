"""The gateway's bus side, as the routers see it: ``GatewayCore``.

It puts together the parts a reader can take one at a time:

* ``state_cache.StateCache``: the latest of each message, the event log, the preview channels
  and the ``LatencyMonitor``;
* ``wiring.BusWiring``: the bus subscriptions and status/liveliness watches that feed the cache;
* ``ui_state``: the JSON object the UI shows, built from a snapshot of the cache;
* ``commands.CommandSender``: e-stop, workflow actions and goals (goals are queries: the robot
  decides).

Bus callbacks run on transport threads; nothing here waits on a browser.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

from shared import messages as m
from shared.bus import BaseBus

from .commands import CommandSender, GoalResult
from .goals import GoalVerdict
from .latency import prometheus_text
from .settings import GatewaySettings
from .state_cache import VIEWS, StateCache
from .ui_state import ui_state
from .wiring import BusWiring

__all__ = ["VIEWS", "GatewayCore", "GoalResult"]


class GatewayCore:
    def __init__(self, bus: BaseBus, settings: GatewaySettings) -> None:
        self.bus = bus
        self.settings = settings
        self.cache = StateCache(settings, bus.clock, bus.service)
        self.wiring = BusWiring(bus, self.cache)
        self.commands = CommandSender(bus, self.cache, settings)
        self.monitor = self.cache.monitor
        self.previews = self.cache.previews
        self._state_cache: tuple[float, str] | None = None
        self._state_lock = threading.Lock()

    def start(self) -> None:
        self.wiring.start()

    def close(self) -> None:
        self.wiring.close()

    # ------------------------------------------------------------------------------ commands

    def estop(self, reason: str = "operator") -> None:
        self.commands.estop(reason)

    def operator(self, action: str, note: str = "") -> None:
        self.commands.operator(action, note)

    def check_goal(
        self, view: str, px: list[float], bscan_seq: int | None = None
    ) -> tuple[GoalVerdict, m.BScanPerception | None]:
        return self.commands.check_goal(view, px, bscan_seq)

    def submit_goal(self, view: str, px: list[float], bscan_seq: int | None = None) -> GoalResult:
        return self.commands.submit_goal(view, px, bscan_seq)

    # ------------------------------------------------------------------------------- reading

    def on_status(self, st: m.ServiceStatus) -> None:
        """A service's periodic status (from the bus, or injected by tests and in-process runs)."""
        self.cache.on_status(st)

    def image_dims(self, view: str) -> tuple[int, int]:
        return self.cache.image_dims(view)

    def perception_for(self, bscan_seq: int | None) -> m.BScanPerception | None:
        return self.cache.perception_for(bscan_seq)

    def services(self, now: float) -> dict[str, Any]:
        return self.cache.services(now)

    def models(self) -> dict[str, str]:
        return self.cache.models()

    def state(self) -> dict[str, Any]:
        """What the UI shows: overlays, workflow, robot, status (JSON-ready)."""
        return ui_state(self.cache.snapshot(), self.settings.auth_required)

    def state_json(self, max_age_s: float = 0.02) -> str:
        """``state()`` as JSON, shared by every client within ``max_age_s``."""
        cached = self._state_cache
        if cached is not None and time.monotonic() - cached[0] < max_age_s:
            return cached[1]
        with self._state_lock:  # one build at a time: a burst of requests waits for it and shares it
            cached = self._state_cache
            if cached is not None and time.monotonic() - cached[0] < max_age_s:
                return cached[1]
            text = json.dumps(self.state(), separators=(",", ":"), allow_nan=False)
            self._state_cache = (time.monotonic(), text)
            return text

    def metrics(self) -> dict[str, Any]:
        """The latency monitor (the gateway's own status included) and the preview totals."""
        return self.cache.monitor_snapshot(self.bus.status)

    def prometheus(self) -> str:
        snap = self.metrics()
        alive = self.services(snap["t"])
        previews = snap["previews"]
        extra = [
            (
                "eyesurg_service_up",
                "gauge",
                "1 if the service is alive (liveliness token or fresh status).",
                [({"service": k}, 1.0 if v["alive"] else 0.0) for k, v in alive.items()],
            ),
            (
                "eyesurg_gateway_preview_frames_total",
                "counter",
                "Preview frames sent to / skipped for browsers.",
                [({"view": v, "result": r}, float(t[r])) for v, t in previews.items() for r in ("sent", "skipped")]
                + [({"view": v, "result": "received"}, float(t["received"])) for v, t in previews.items()],
            ),
            (
                "eyesurg_gateway_preview_clients",
                "gauge",
                "Browsers connected to each live view.",
                [({"view": v}, float(t["clients"])) for v, t in previews.items()],
            ),
        ]
        return prometheus_text(snap, extra)
