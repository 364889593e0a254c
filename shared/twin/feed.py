"""Bus glue for the twin: the ``SIM_TRUTH`` stream as the ``truth(t)`` callable of the simulated drivers.

In the Zenoh runtime the simulated robot lives in the robot service, while the simulated camera
and OCT scanner live in the OCT (or inference) service; they meet through the simulation-only
``SIM_TRUTH`` topic, whose payload is ``ToolTruth.to_dict()``.  ``SimTruthFeed`` keeps the latest
truth and answers ``truth(t)`` for a render time ``t``: with extrapolation on, the joint positions
are carried forward with the velocity estimated from the last two messages (bounded by
``max_extrapolation_s``) and the tip and needle direction recomputed from the kinematic model, so
a B-scan rendered between two truth messages sees the needle where it is, not where it was.

Only simulated drivers and evaluation may use this; nothing that steers the robot.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.kinematics import RobotModel
from shared.twin.tool import ToolTruth


class TruthTracker:
    """The latest truth and a velocity estimate; ``at(t)`` extrapolates (no I/O, thread safe)."""

    def __init__(self, model: RobotModel | None = None, *, extrapolate: bool = True,
                 max_extrapolation_s: float = 0.1) -> None:
        self.model = model or RobotModel()
        self.extrapolate = extrapolate
        self.max_extrapolation_s = max_extrapolation_s
        self._lock = threading.Lock()
        self._latest: ToolTruth | None = None
        self._qd = np.zeros(5)
        self.received = 0

    def push(self, truth: ToolTruth) -> None:
        with self._lock:
            prev = self._latest
            if prev is not None and truth.time < prev.time:
                return  # out of order
            if prev is not None and truth.time > prev.time:
                dt = truth.time - prev.time
                qd = (np.asarray(truth.q, float) - np.asarray(prev.q, float)) / dt
                self._qd = qd if dt < 0.5 else np.zeros(5)
            self._latest = truth
            self.received += 1

    def latest(self) -> ToolTruth | None:
        with self._lock:
            return self._latest

    def at(self, t: float) -> ToolTruth | None:
        with self._lock:
            tr, qd = self._latest, self._qd.copy()
        if tr is None:
            return None
        if not self.extrapolate:
            return tr
        dt = float(np.clip(t - tr.time, 0.0, self.max_extrapolation_s))
        if dt == 0.0 or not np.any(qd):
            return tr
        q = np.asarray(tr.q, float) + qd * dt
        tip = self.model.tip(q)
        d = self.model.needle_direction(q)
        return replace(tr, time=float(tr.time + dt), q=[float(v) for v in q], tip=[float(v) for v in tip],
                       direction=[float(v) for v in d])


class SimTruthFeed:
    """Subscribes to ``SIM_TRUTH`` on ``bus``; ``truth(t)`` is what the sim drivers take.

    Until the first message arrives ``truth(t)`` returns ``fallback(t)`` (for instance
    ``lambda t: rig.static_truth(None, t)``, the robot standing at its start pose), or None.
    """

    def __init__(self, bus: Any, *, model: RobotModel | None = None, extrapolate: bool = True,
                 max_extrapolation_s: float = 0.1, fallback: Callable[[float], ToolTruth] | None = None) -> None:
        self.tracker = TruthTracker(model, extrapolate=extrapolate, max_extrapolation_s=max_extrapolation_s)
        self.fallback = fallback
        self.bad = 0
        self._sub = bus.subscribe(tp.SIM_TRUTH, self._on_msg)

    def _on_msg(self, msg: m.SimTruth) -> None:
        try:
            self.tracker.push(ToolTruth.from_dict(msg.payload))
        except (TypeError, ValueError, KeyError):
            self.bad += 1

    def truth(self, t: float) -> ToolTruth | None:
        tr = self.tracker.at(t)
        if tr is None and self.fallback is not None:
            return self.fallback(t)
        return tr

    def latest(self) -> ToolTruth | None:
        return self.tracker.latest()

    def close(self) -> None:
        self._sub.close()


def truth_message(truth: ToolTruth) -> m.SimTruth:
    """The ``SIM_TRUTH`` message for ``truth`` (what a simulated robot publishes)."""
    msg = m.SimTruth(payload=truth.to_dict())
    msg.header.capture_time = float(truth.time)
    return msg
