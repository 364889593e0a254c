"""Bus glue for the twin: the ``SIM_TRUTH`` stream as the ``truth(t)`` callable of the simulated drivers.

In the Zenoh runtime the simulated robot lives in the robot service, while the simulated camera
and OCT scanner live in the OCT (or inference) service; they meet through the simulation-only
``SIM_TRUTH`` topic, whose payload is ``ToolTruth.to_dict()``.  ``SimTruthFeed`` keeps the latest
truth and answers ``truth(t)`` for a render time ``t``: with extrapolation on, the joint positions
are carried forward with the velocity estimated from the last two messages (bounded by
``max_extrapolation_s``) and the tip and needle direction recomputed from the kinematic model, so
a B-scan rendered between two truth messages sees the needle where it is, not where it was.

The truth topic is input like any other, so what it is fed is checked before it is used
(``truth_problem``): every number finite, every vector of its length, a time that is neither
negative nor absurd (``MAX_TIME_S``) nor more than ``max_future_s`` ahead of the receiver's clock,
and never older than the latest truth taken.  A truth from the far future would otherwise stay the
latest for good (every later one looks out of order) and stop the renderers that wait for it; a
refused one is counted (``TruthTracker.refused``, ``SimTruthFeed.bad``) and the latest stays.

Only simulated drivers and evaluation may use this; nothing that steers the robot.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from shared import messages as m
from shared import topics as tp
from shared.kinematics import RobotModel
from shared.twin.tool import ToolTruth

MAX_FUTURE_S = 1.0  # a truth stamped further ahead of the receiver's clock is refused
MAX_TIME_S = 1e10  # s: more than any clock of this system reads (Unix time in the year 2286)
_SCALARS = ("time", "indentation", "depth_below_ilm", "depth_in_tissue", "retina_thickness")
_VECTORS = {"q": 5, "tip": 3, "direction": 3, "contact_xy": 2, "eye_offset": 3}


def _finite(x: Any) -> bool:
    return (
        isinstance(x, (int, float, np.integer, np.floating))
        and not isinstance(x, (bool, np.bool_))
        and math.isfinite(x)
    )


def truth_problem(truth: ToolTruth, now: float | None = None, max_future_s: float = MAX_FUTURE_S) -> str | None:
    """Why ``truth`` cannot be used, or None: a value that is not a finite number, a vector of the
    wrong length, a time below 0 or above ``MAX_TIME_S``, or more than ``max_future_s`` ahead of
    ``now`` (the receiver's clock, when known)."""
    for name in _SCALARS:
        v = getattr(truth, name)
        if not _finite(v):
            return f"{name} must be a finite number, got {v!r:.40}"
    for name, n in _VECTORS.items():
        v = getattr(truth, name)
        if not isinstance(v, (list, tuple, np.ndarray)) or len(v) != n or not all(_finite(x) for x in v):
            return f"{name} must be {n} finite numbers"
    if not isinstance(truth.punctured, (bool, np.bool_)):
        return "punctured must be a boolean"
    if not 0.0 <= truth.time <= MAX_TIME_S:
        return f"time {truth.time:g} s is outside [0, {MAX_TIME_S:g}] s"
    if now is not None and truth.time > now + max_future_s:
        return f"time {truth.time:g} s is {truth.time - now:.3g} s ahead of this clock (limit {max_future_s:g} s)"
    return None


class TruthTracker:
    """The latest truth and a velocity estimate; ``at(t)`` extrapolates (no I/O, thread safe).

    ``clock`` (the receiver's, seconds) lets ``push`` refuse truths from the future; without it
    only the absolute bounds of ``truth_problem`` apply."""

    def __init__(
        self,
        model: RobotModel | None = None,
        *,
        extrapolate: bool = True,
        max_extrapolation_s: float = 0.1,
        clock: Callable[[], float] | None = None,
        max_future_s: float = MAX_FUTURE_S,
    ) -> None:
        self.model = model or RobotModel()
        self.extrapolate = extrapolate
        self.max_extrapolation_s = max_extrapolation_s
        self.clock = clock
        self.max_future_s = max_future_s
        self._lock = threading.Lock()
        self._latest: ToolTruth | None = None
        self._qd = np.zeros(5)
        self.received = 0
        self.refused = 0
        self.last_problem: str | None = None

    def push(self, truth: ToolTruth) -> bool:
        """Take ``truth`` as the latest; False (counted in ``refused``) if it is unusable or older
        than the latest."""
        problem = truth_problem(truth, self.clock() if self.clock is not None else None, self.max_future_s)
        with self._lock:
            prev = self._latest
            if problem is None and prev is not None and truth.time < prev.time:
                problem = f"time {truth.time:g} s is older than the latest {prev.time:g} s"
            if problem is not None:
                self.refused += 1
                self.last_problem = problem
                return False
            if prev is not None and truth.time > prev.time:
                dt = truth.time - prev.time
                qd = (np.asarray(truth.q, float) - np.asarray(prev.q, float)) / dt
                self._qd = qd if dt < 0.5 else np.zeros(5)
            self._latest = truth
            self.received += 1
            return True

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
        return replace(
            tr,
            time=float(tr.time + dt),
            q=[float(v) for v in q],
            tip=[float(v) for v in tip],
            direction=[float(v) for v in d],
        )


class SimTruthFeed:
    """Subscribes to ``SIM_TRUTH`` on ``bus``; ``truth(t)`` is what the sim drivers take.

    Until the first message arrives ``truth(t)`` returns ``fallback(t)`` (for instance
    ``lambda t: rig.static_truth(None, t)``, the robot standing at its start pose), or None.
    Messages that are not a usable truth (see ``truth_problem``; the bus clock is the receiver's)
    are counted in ``bad``.
    """

    def __init__(
        self,
        bus: Any,
        *,
        model: RobotModel | None = None,
        extrapolate: bool = True,
        max_extrapolation_s: float = 0.1,
        fallback: Callable[[float], ToolTruth] | None = None,
        max_future_s: float = MAX_FUTURE_S,
    ) -> None:
        self.tracker = TruthTracker(
            model,
            extrapolate=extrapolate,
            max_extrapolation_s=max_extrapolation_s,
            clock=bus.clock.now,
            max_future_s=max_future_s,
        )
        self.fallback = fallback
        self.bad = 0
        self._sub = bus.subscribe(tp.SIM_TRUTH, self._on_msg)

    def _on_msg(self, msg: m.SimTruth) -> None:
        try:
            truth = ToolTruth.from_dict(msg.payload)
        except (TypeError, ValueError, KeyError):
            self.bad += 1
            return
        if not self.tracker.push(truth):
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
