"""A deterministic discrete-event scheduler on a ``SimClock``.

Periodic tasks (camera frames, B-scans, inference, control) and one-off events run in time order;
ties break by registration order, so a run is a pure function of its seed and inputs.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

from shared.clock import SimClock


@dataclass(order=True)
class _Event:
    t: float
    order: int
    fn: Callable[[float], object] = field(compare=False)  # what it returns is ignored
    period: float | None = field(compare=False, default=None)
    name: str = field(compare=False, default="")
    cancelled: bool = field(compare=False, default=False)


class Scheduler:
    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self._heap: list[_Event] = []
        self._order = itertools.count()
        self.counts: dict[str, int] = {}

    def every(self, name: str, period: float, fn: Callable[[float], object], phase: float = 0.0) -> _Event:
        if period <= 0:
            raise ValueError(f"period of {name} must be positive")
        ev = _Event(self.clock.now() + phase, next(self._order), fn, period, name)
        heapq.heappush(self._heap, ev)
        return ev

    def at(self, t: float, fn: Callable[[float], object], name: str = "event") -> _Event:
        ev = _Event(max(t, self.clock.now()), next(self._order), fn, None, name)
        heapq.heappush(self._heap, ev)
        return ev

    def run(self, until: float, stop: Callable[[], bool] | None = None) -> float:
        """Run events up to time ``until`` (s) or until ``stop()`` is true; returns the time reached."""
        while self._heap and self._heap[0].t <= until:
            ev = heapq.heappop(self._heap)
            if ev.cancelled:
                continue
            self.clock.set(max(ev.t, self.clock.now()))
            ev.fn(ev.t)
            self.counts[ev.name] = self.counts.get(ev.name, 0) + 1
            if ev.period is not None and not ev.cancelled:
                ev.t += ev.period
                ev.order = next(self._order)
                heapq.heappush(self._heap, ev)
            if stop is not None and stop():
                return self.clock.now()
        self.clock.set(max(until, self.clock.now()))
        return self.clock.now()
