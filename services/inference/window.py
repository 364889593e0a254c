"""Where in the next B-scan the layer network looks: a row window that follows the needle and the retina.

A tracking B-scan is 1024 rows deep (2.7 mm) but near the retina everything the controller needs -- the
needle tip and base, ILM and RPE -- lies within a few hundred rows.  Running the layer network on a band
of ``height`` rows (half the B-scan by default) halves its cost; on held-out twin B-scans its errors were
the same as on whole B-scans (ILM/RPE MAE 0.31/0.39 px both; see README "Perception").  The keypoint
network found the tip as well in a window but not the base (the engine keeps it on whole B-scans).

The window is placed from the previous B-scan's result: it must contain the tip, the base and every
valid ILM and RPE row with ``margin`` rows to spare (the tip moves at most ~40 rows between B-scans at
1 mm/s and 20 B-scans/s; 48 rows are 125 µm).  Anything else looks at the whole B-scan: no confident
tip, too few layer A-lines, a span that does not fit, a held (stale) or non-tracking scan, and every
``full_every``-th B-scan regardless, so a window can never keep the networks from seeing something
that appeared elsewhere for more than that many frames.  Results are reported in whole-B-scan rows
either way.  Plain Python, no I/O; both runtimes use it through ``InferenceNode``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.trust import MIN_CONFIDENCE


@dataclass(frozen=True)
class WindowConfig:
    height: int = 512  # rows (full resolution); 0 turns windows off.  The engine must support it
    margin: int = 48  # rows kept free above the highest and below the lowest feature
    full_every: int = 10  # every n-th B-scan is looked at whole
    min_tip_confidence: float = MIN_CONFIDENCE
    min_layer_fraction: float = 0.2  # of A-lines with both layers, to trust the layers' extent
    align: int = 2  # window start rounded to this (the networks' input scale)


class RowWindow:
    """Call ``choose`` before a B-scan and ``update`` with its result."""

    def __init__(self, config: WindowConfig, n_rows: int = 1024) -> None:
        self.config = config
        self.n_rows = int(n_rows)
        self._next: tuple[int, int] | None = None
        self._since_full = 0
        self.n_window = 0
        self.n_full = 0

    @property
    def enabled(self) -> bool:
        return 0 < self.config.height < self.n_rows

    def choose(self, n_rows: int, tracking: bool = True, stale: bool = False) -> tuple[int, int] | None:
        """The rows ``(r0, r1)`` to look at in the next B-scan, or ``None`` for the whole B-scan."""
        c = self.config
        whole = (
            not self.enabled
            or n_rows != self.n_rows
            or not tracking
            or stale
            or self._next is None
            or self._since_full + 1 >= c.full_every
        )
        if whole:
            self._since_full = 0
            self.n_full += 1
            return None
        self._since_full += 1
        self.n_window += 1
        return self._next

    def update(
        self,
        tip_px: tuple[float, float],
        base_px: tuple[float, float],
        tip_confidence: float,
        ilm_row: np.ndarray,
        rpe_row: np.ndarray,
        layer_valid: np.ndarray,
    ) -> None:
        """Place the next window from this B-scan's result (whole-B-scan rows)."""
        c = self.config
        self._next = None
        if not self.enabled:
            return
        valid = np.asarray(layer_valid, bool) & np.isfinite(ilm_row) & np.isfinite(rpe_row)
        rows = [tip_px[1], base_px[1]]
        if not (
            tip_confidence >= c.min_tip_confidence and np.isfinite(rows).all() and valid.mean() >= c.min_layer_fraction
        ):
            return
        top = min(min(rows), float(np.min(np.asarray(ilm_row)[valid]))) - c.margin
        bottom = max(max(rows), float(np.max(np.asarray(rpe_row)[valid]))) + c.margin
        if bottom - top > c.height:
            return
        r0 = 0.5 * (top + bottom) - 0.5 * c.height
        r0 = int(np.clip(round(r0 / c.align) * c.align, 0, self.n_rows - c.height))
        self._next = (r0, r0 + c.height)
