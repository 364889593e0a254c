"""The retina's vertical motion under the needle, predicted over the pipeline's latency.

Breathing and the ocular pulse move the retina by tens of µm at up to a few hundred µm/s; a B-scan
reaches the workflow a few tens of ms after its capture, during which the retina moved on.  Each
trusted B-scan gives the RPE's height in the robot frame under the tip (the tip's height at capture
less its distance to the RPE); ``RetinaMotion`` fits a line to those of the last ``window_s`` and
predicts the RPE's height now (at most ``max_horizon_s`` ahead of the newest), so the insertion
judges its clearance against where the retina is, not where it was.  Plain Python; no I/O.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class RetinaMotion:
    def __init__(self, window_s: float = 0.4, max_horizon_s: float = 0.25, min_samples: int = 3) -> None:
        self.window_s = window_s
        self.max_horizon_s = max_horizon_s
        self.min_samples = min_samples
        self._z: deque[tuple[float, float]] = deque(maxlen=64)  # (capture time, RPE height in the robot frame)

    def reset(self) -> None:
        self._z.clear()

    def observe(self, capture_t: float, rpe_z_m: float) -> None:
        if self._z and capture_t <= self._z[-1][0]:
            return
        self._z.append((float(capture_t), float(rpe_z_m)))

    def velocity(self) -> float | None:
        """The RPE's vertical velocity (m/s, up positive) over the window, or None."""
        pts = self._recent()
        if pts is None:
            return None
        t, z = pts
        return float(np.polyfit(t - t[-1], z, 1)[0])

    def rpe_z(self, t_now: float) -> float | None:
        """The RPE's height now, predicted from the recent B-scans (None: too few of them)."""
        pts = self._recent()
        if pts is None:
            return None
        t, z = pts
        slope, icpt = np.polyfit(t - t[-1], z, 1)
        h = float(np.clip(t_now - t[-1], 0.0, self.max_horizon_s))
        return float(icpt + slope * h)

    def _recent(self) -> tuple[np.ndarray, np.ndarray] | None:
        if not self._z:
            return None
        t_last = self._z[-1][0]
        pts = [(t, z) for t, z in self._z if t >= t_last - self.window_s]
        if len(pts) < self.min_samples:
            return None
        a = np.asarray(pts)
        if float(np.ptp(a[:, 0])) < 1e-3:
            return None
        return a[:, 0], a[:, 1]
