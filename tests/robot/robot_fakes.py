"""A robot driver for node tests: integrates the commanded joint velocities on a simulated clock."""

from __future__ import annotations

import numpy as np

from shared.clock import SimClock
from shared.devices import JointState, OperatingState, RobotDriver


class FakeDriver(RobotDriver):
    """Integrates the commanded joint velocities on the clock; records hold() calls."""

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.q = np.zeros(5)
        self.qdot = np.zeros(5)
        self.t = clock.now()
        self.holds = 0
        self.enabled = False

    def _advance(self) -> None:
        now = self.clock.now()
        self.q = self.q + (now - self.t) * self.qdot
        self.t = now

    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False

    def operating_state(self) -> OperatingState:
        return OperatingState.ENABLED if self.enabled else OperatingState.DISABLED

    def measured_js(self) -> JointState:
        self._advance()
        return JointState(position=self.q.copy(), velocity=self.qdot.copy(), time=self.t)

    def servo_jv(self, qdot: np.ndarray) -> None:
        self._advance()
        self.qdot = np.asarray(qdot, float).copy()

    def hold(self) -> None:
        self._advance()
        self.qdot = np.zeros(5)
        self.holds += 1
