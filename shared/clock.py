"""Clocks: the one notion of time every logic class and driver reads.

``RealClock`` is the Zenoh runtime's (monotonic for durations, wall time for stamps that cross
machines); ``SimClock`` is the lockstep runtime's, advanced explicitly so campaigns are
deterministic and faster than real time.  Logic classes never call ``time.time()`` themselves.
"""

from __future__ import annotations

import time


class Clock:
    def now(self) -> float:
        raise NotImplementedError

    def sleep_until(self, t: float) -> None:
        raise NotImplementedError


class RealClock(Clock):
    def now(self) -> float:
        return time.time()

    def sleep_until(self, t: float) -> None:
        dt = t - time.time()
        if dt > 0:
            time.sleep(dt)


class SimClock(Clock):
    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        if dt < 0:
            raise ValueError("time cannot go backwards")
        self._t += dt

    def set(self, t: float) -> None:
        if t < self._t:
            raise ValueError("time cannot go backwards")
        self._t = t

    def sleep_until(self, t: float) -> None:
        if t > self._t:
            self._t = t
