"""What the gateway hears on the bus, and where each message goes.

Callback subscriptions (every message seen once, at once, decoded and counted by the bus) to the
previews, detections, B-scan perceptions, robot state and commands, task state, supervisor stops,
calibration and trial records, plus the bus's rig-wide watches of every service's status and
liveliness token, all feeding the ``StateCache``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

from shared import topics as tp
from shared.bus import BaseBus, Watch

from .state_cache import VIEWS, StateCache


class BusWiring:
    def __init__(self, bus: BaseBus, cache: StateCache) -> None:
        self.bus = bus
        self.cache = cache
        self._watches: list[Watch] = []
        self._started = False

    def start(self) -> None:
        if self._started:
            return
        self._started = True
        b, c = self.bus, self.cache
        for view, topic in VIEWS.items():
            # cast: mypy cannot infer a lambda whose default binds the loop variable
            b.subscribe(topic, cast(Callable[[Any], None], lambda msg, v=view: c.on_preview(v, msg)))
        b.subscribe(tp.TOOL_DETECTION, c.on_detection)
        b.subscribe(tp.BSCAN_PERCEPTION, c.on_perception)
        b.subscribe(tp.ROBOT_STATE, c.on_robot)
        b.subscribe(tp.ROBOT_COMMAND, c.on_command)
        b.subscribe(tp.TASK_STATE, c.on_task)
        b.subscribe(tp.SUPERVISOR_STOP, c.on_stop)
        b.subscribe(tp.CALIBRATION, c.on_calibration)
        b.subscribe(tp.TRIAL_RECORD, c.on_trial)
        self._watches.append(b.watch_status(c.on_status))
        self._watches.append(b.watch_liveliness(c.on_liveliness, history=True))

    def close(self) -> None:
        """Stop the status and liveliness watches (the subscriptions end with the bus)."""
        for w in self._watches:
            w.close()
        self._watches.clear()
