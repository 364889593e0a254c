"""Where in the next camera frame the microscope network looks: a crop that follows the needle.

The needle's tip and base (50 px behind the tip along the shaft) cover a small part of the 640x480 frame;
running the microscope network on a ``size`` crop around them instead of the whole frame cuts its cost by
the area ratio (320x448 of 480x640: 0.47).  ``eval_crop.py`` measures the crop's held-out errors against
the whole frame's, on the same images, before a configuration ships.

The crop is placed from the previous frame's result: it must contain the tip and the base with ``margin``
pixels to spare (48 px are 0.65 mm at the twin's 13.7 µm/px).
Anything else looks at the whole frame: no confident tip or base, a result within ``edge`` pixels of a crop
border that is not the frame's border (the needle may be leaving it), and every ``full_every``-th frame
regardless, so a crop can never keep the network from seeing something that appeared elsewhere for more
than that many frames.  Results are reported in frame pixels either way.  Plain Python, no I/O; both
runtimes use it through ``InferenceNode``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.trust import MIN_CONFIDENCE


@dataclass(frozen=True)
class CropConfig:
    size: tuple[int, int] = (320, 448)  # (rows, cols), full resolution; (0, 0) turns crops off
    margin: int = 48  # px kept free around the tip and the base when placing the crop
    edge: int = 16  # a result this close to an inner crop border sends the next frame whole
    full_every: int = 10  # every n-th frame is looked at whole
    min_confidence: float = MIN_CONFIDENCE  # tip and base both, to place a crop from them
    align: int = 2  # crop corner rounded to this (the network's input scale)


class FrameCrop:
    """Call ``choose`` before a frame and ``update`` with its result."""

    def __init__(self, config: CropConfig, frame_size: tuple[int, int] = (480, 640)) -> None:
        self.config = config
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self._next: tuple[int, int] | None = None
        self._last: tuple[int, int] | None = None  # the crop the latest result came from
        self._since_full = 0
        self.n_crop = 0
        self.n_full = 0

    @property
    def enabled(self) -> bool:
        (h, w), (fh, fw) = self.config.size, self.frame_size
        return 0 < h <= fh and 0 < w <= fw and (h, w) != (fh, fw)

    def choose(self, frame_size: tuple[int, int]) -> tuple[int, int] | None:
        """The top-left corner (row, col) of the crop to look at in the next frame, or ``None`` for all of it."""
        whole = (
            not self.enabled
            or tuple(frame_size[:2]) != self.frame_size
            or self._next is None
            or self._since_full + 1 >= self.config.full_every
        )
        self._last = None if whole else self._next
        if whole:
            self._since_full = 0
            self.n_full += 1
            return None
        self._since_full += 1
        self.n_crop += 1
        return self._next

    def _near_inner_edge(self, points: np.ndarray) -> bool:
        if self._last is None:
            return False
        (r0, c0), (h, w), (fh, fw) = self._last, self.config.size, self.frame_size
        e = self.config.edge
        u, v = points[:, 0], points[:, 1]
        return bool(
            (c0 > 0 and (u < c0 + e).any())
            or (c0 + w < fw and (u > c0 + w - e).any())
            or (r0 > 0 and (v < r0 + e).any())
            or (r0 + h < fh and (v > r0 + h - e).any())
        )

    def update(
        self, tip_px: tuple[float, float], base_px: tuple[float, float], tip_confidence: float, base_confidence: float
    ) -> None:
        """Place the next crop from this frame's result ((u, v) frame pixels)."""
        c = self.config
        self._next = None
        if not self.enabled:
            return
        pts = np.array([tip_px, base_px], float)
        if not (np.isfinite(pts).all() and min(tip_confidence, base_confidence) >= c.min_confidence):
            return
        if self._near_inner_edge(pts):
            return
        (h, w), (fh, fw) = c.size, self.frame_size
        lo, hi = pts.min(axis=0) - c.margin, pts.max(axis=0) + c.margin
        if hi[0] - lo[0] > w or hi[1] - lo[1] > h:
            return
        centre = 0.5 * (lo + hi)
        c0 = int(np.clip(round((centre[0] - 0.5 * w) / c.align) * c.align, 0, fw - w))
        r0 = int(np.clip(round((centre[1] - 0.5 * h) / c.align) * c.align, 0, fh - h))
        self._next = (r0, c0)
