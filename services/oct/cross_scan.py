"""Where a B-scan across the needle's axis meets the needle: the A-line of its cross-section.

The tracking B-scan runs along the needle; when it keeps missing the tip, the plane lies beside the
needle and nothing in it says on which side.  A B-scan across the axis does: the needle (metal, or a
coated glass pipette) is opaque to the OCT beam and shadows the retina below it.  Each A-line's signal
is its mean above the scan's noise floor (the median sample: most of a B-scan is the empty vitreous);
A-lines with less than ``shadow_frac`` of the median A-line's signal form runs.  A vessel also shadows
the retina below it, but not the nerve fibre layer above it: a run is the needle only if its A-lines'
brightest samples (the ``top_quantile``) stay below ``top_frac`` of the scan's, as nothing of the retina
shows there.  The widest such run of at least ``min_run`` A-lines is the needle, its centre the answer.
On the twin a needle's run keeps 0.1-0.3 of the mean signal and 0.37 of the brightest; a wide vessel's
dips to 0.3 of the mean but keeps 0.7 of the brightest.  Plain numpy, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

MIN_RUN_ALINES = 3  # a needle at least ~30 µm wide at 5 µm per A-line, never one speckle


def needle_aline(
    image: np.ndarray,
    shadow_frac: float = 0.4,
    top_quantile: float = 0.98,
    top_frac: float = 0.5,
    min_run: int = MIN_RUN_ALINES,
) -> float | None:
    """The needle's centre A-line (column) in a cross-scan ``image`` (depth x A-lines), or None."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2 or img.shape[0] < 2 or img.shape[1] < min_run:
        return None
    floor = float(np.median(img))
    signal = img.mean(axis=0) - floor
    k = min(int(top_quantile * img.shape[0]), img.shape[0] - 1)
    top = np.partition(img, k, axis=0)[k] - floor
    ref, ref_top = float(np.median(signal)), float(np.median(top))
    if not (ref > 0.0 and ref_top > 0.0):
        return None
    dark = signal < shadow_frac * ref
    edges = np.flatnonzero(np.diff(np.concatenate(([0], dark.astype(np.int8), [0]))))
    runs = [
        (int(a), int(b))
        for a, b in zip(edges[::2], edges[1::2], strict=True)
        if b - a >= min_run and float(np.median(top[a:b])) < top_frac * ref_top
    ]
    if not runs:
        return None
    start, stop = max(runs, key=lambda r: r[1] - r[0])
    return 0.5 * float(start + stop - 1)


def needle_voltage(image: np.ndarray, v0: np.ndarray, dv: np.ndarray) -> np.ndarray | None:
    """The galvo voltages at which a cross-scan ``V = v0 + t dv`` met the needle, or None."""
    col = needle_aline(image)
    if col is None:
        return None
    tc = -1.0 + (2.0 * col + 1.0) / np.asarray(image).shape[1]
    return np.asarray(v0, float) + tc * np.asarray(dv, float)


def tip_still(history: Sequence[tuple[float, np.ndarray]], still_px: float, still_s: float) -> bool:
    """The detected tip (``(time, px)`` history) has stood within ``still_px`` for ``still_s``."""
    if not history:
        return False
    t_last = history[-1][0]
    recent = [(t, x) for t, x in history if t >= t_last - still_s]
    if len(recent) < 3 or t_last - recent[0][0] < 0.8 * still_s:
        return False
    a = np.asarray([x for _, x in recent])
    return float(np.max(np.linalg.norm(a - a.mean(axis=0), axis=1))) <= still_px


class CrossScans:
    """When the plane search asks for cross-scans, and which of their needles it takes.

    Looking (``misses`` B-scans in a row missed the tip): through the detected tip, then behind and ahead
    of it (an estimate ahead of the true tip has no shaft under it; a net's base may be flipped).
    Refining (a lock, the tip still): one behind the tip, again after the tip moved or was lowered (the
    parallax changes the offset the needle needs); its needle counts only near the lock.  ``config`` is
    the planner's (``cross_*`` fields)."""

    def __init__(self, config: Any) -> None:
        self.c = config
        self.misses = 0  # B-scans in a row that missed the tip, since the last hit or cross-scan
        self.along: list[float] = []  # cross-scans still to run: where along the axis, in cross_scan_behind_m
        self.refining = False  # the cross-scan out refines a lock (rather than looks for a lost needle)
        self.refined_at: tuple[np.ndarray, float | None] | None = None  # (tip px, height) of the last refinement
        self.n_scans = self.n_found = self.n_refined = 0

    def new_track(self) -> None:
        self.misses, self.along, self.refined_at = 0, [], None

    def miss(self) -> None:
        self.misses += 1

    def hit(self, new_lock: bool) -> None:
        self.misses = 0
        if new_lock:
            self.refined_at = None  # refine it once the needle stands still

    def next_along(self, locked: bool, tip: np.ndarray, height: float | None, still: bool) -> float | None:
        """Where along the axis the next cross-scan goes (in ``cross_scan_behind_m``, + behind), or None."""
        c = self.c
        if not self.along:
            if self.misses >= c.cross_scan_after_misses:
                self.misses, self.refining, self.along = 0, False, [0.0, 1.0, -1.0]
            elif c.cross_refine and locked and still and self._refine_due(tip, height):
                self.refining, self.along = True, [1.0]
                self.refined_at = (np.asarray(tip, float).copy(), height)
            else:
                return None
        self.n_scans += 1
        return self.along.pop(0)

    def _refine_due(self, tip: np.ndarray, height: float | None) -> bool:
        if self.refined_at is None:
            return True
        tip0, h0 = self.refined_at
        lowered = h0 is not None and height is not None and abs(height - h0) > self.c.cross_refine_again_m
        return float(np.linalg.norm(np.asarray(tip, float) - tip0)) > self.c.cross_refine_again_px or lowered

    def take(self, across_m: float, locked_m: float) -> bool:
        """Whether the needle found ``across_m`` beside the detected tip is taken (the lock at ``locked_m``)."""
        if not math.isfinite(across_m) or abs(across_m) > self.c.cross_scan_max_offset_m:
            return False
        if self.refining and abs(across_m - locked_m) > self.c.cross_refine_max_m:
            return False  # not the needle the lock shows
        self.n_found += 1
        self.n_refined += int(self.refining)
        self.along = []
        return True
