"""The retina's own vertical motion, measured away from the needle and predicted over the pipeline's latency.

Breathing and the ocular pulse move the whole retina by tens of µm at up to a few hundred µm/s; a
B-scan reaches the workflow a few tens of ms after its capture, during which the retina moved on.  The
needle deforms the retina only locally: it pushes a dimple into it, and the dimple springs back when the
tip punctures the ILM, so the RPE right under the tip moves with the needle, not with the eye.  Each
trusted B-scan therefore gives the RPE's height over a reference stretch *ahead of the tip*,
``exclude_m`` to ``reach_m`` along the B-scan from the tip on the side away from the needle's base
(depth rows are heights in the scanner's frame), and that stretch's slope along the needle's axis.
As the needle moves along its axis the stretch slides over the curved retina with it: the slope times
the tip's own move is taken out, so what remains is the retina's motion, whose line over the last
``window_s`` gives its velocity.

``rise`` predicts how far the RPE under the tip rose since a B-scan's capture: the retina's motion
(extrapolated at most ``max_horizon_s`` past the newest B-scan) plus the slope under the tip's move
since.  The insertion judges the clearance under the tip, carried forward from its B-scan, against it.
Plain Python; no I/O.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from services.robot.logic.types import BScanPerception


@dataclass(frozen=True)
class RetinaSample:
    """One trusted B-scan's reference stretch: the RPE's mean height there (m, up positive, the scanner's
    frame), its slope along the needle's axis (m/m, rising ahead positive), the tip's position along the
    axis at the capture (m, robot frame)."""

    capture_t: float
    height_m: float
    slope: float
    along_m: float


class RetinaMotion:
    def __init__(
        self,
        window_s: float = 0.4,
        max_horizon_s: float = 0.25,
        min_samples: int = 3,
        exclude_m: float = 0.6e-3,
        reach_m: float = 1.2e-3,
        min_columns: int = 20,
    ) -> None:
        self.window_s = window_s
        self.max_horizon_s = max_horizon_s
        self.min_samples = min_samples
        # The reference stretch of RPE: beyond the needle's dimple (a few hundred µm wide), within the B-scan.
        self.exclude_m = exclude_m
        self.reach_m = reach_m
        self.min_columns = min_columns
        self._last: RetinaSample | None = None
        self._z: deque[tuple[float, float]] = deque(maxlen=64)  # (capture time, the retina's own height)

    def reset(self) -> None:
        self._last = None
        self._z.clear()

    def reference(self, b: BScanPerception) -> tuple[float, float] | None:
        """(mean height, slope) of the RPE over B-scan ``b``'s reference stretch ahead of the tip; None
        without enough segmented columns there."""
        if b.tip_px is None:
            return None
        g = b.geometry
        cols = np.arange(len(b.rpe_row))
        ahead = (cols - b.tip_px[0]) * g.aline_spacing_m
        if b.base_px is not None and b.base_px[0] > b.tip_px[0]:
            ahead = -ahead
        signs = (1.0,) if b.base_px is not None and b.base_px[0] != b.tip_px[0] else (1.0, -1.0)
        a, h = [], []
        for sign in signs:
            sel = (sign * ahead >= self.exclude_m) & (sign * ahead <= self.reach_m)
            sel &= b.layer_valid & np.isfinite(b.rpe_row)
            a.append(ahead[sel])
            h.append(-b.rpe_row[sel] * g.depth_spacing_m)
        a_all, h_all = np.concatenate(a), np.concatenate(h)
        if len(a_all) < self.min_columns:
            return None
        return float(np.mean(h_all)), float(np.polyfit(a_all, h_all, 1)[0])

    def observe(self, b: BScanPerception, along_m: float) -> None:
        """Take a trusted B-scan; ``along_m``: the tip's position along the needle's axis at its capture."""
        ref = self.reference(b)
        if ref is None:
            return
        s = RetinaSample(b.capture_t, ref[0], ref[1], float(along_m))
        last = self._last
        if last is not None and s.capture_t <= last.capture_t:
            return
        self._last = s
        if last is None or s.capture_t - last.capture_t > self.window_s:
            self._z.clear()
            self._z.append((s.capture_t, 0.0))
            return
        slid = 0.5 * (last.slope + s.slope) * (s.along_m - last.along_m)
        self._z.append((s.capture_t, self._z[-1][1] + (s.height_m - last.height_m) - slid))

    def velocity(self) -> float | None:
        """The retina's own vertical velocity (m/s, up positive) over the window, or None."""
        fit = self._fit()
        return None if fit is None else fit[0]

    def rise(self, since_t: float, t_now: float, moved_along_m: float = 0.0) -> float | None:
        """How far the RPE under the tip is predicted to have risen from ``since_t`` to ``t_now`` (m;
        negative: it fell), the tip having moved ``moved_along_m`` along the axis since; None with too few
        recent B-scans."""
        fit = self._fit()
        if fit is None or self._last is None:
            return None
        v, t_last = fit
        lo, hi = t_last - self.window_s, t_last + self.max_horizon_s
        own = v * (float(np.clip(t_now, lo, hi)) - float(np.clip(since_t, lo, hi)))
        return own + self._last.slope * moved_along_m

    def _fit(self) -> tuple[float, float] | None:
        """(velocity, newest capture time) of the line through the window's heights."""
        if not self._z:
            return None
        t_last = self._z[-1][0]
        pts = [(t, z) for t, z in self._z if t >= t_last - self.window_s]
        if len(pts) < self.min_samples:
            return None
        a = np.asarray(pts)
        if float(np.ptp(a[:, 0])) < 1e-3:
            return None
        return float(np.polyfit(a[:, 0] - t_last, a[:, 1], 1)[0]), t_last
