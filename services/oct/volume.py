"""C-scan volumes acquired while tool tracking continues: which scan the OCT runs next.

A ``VolumeRequest`` asks for N slices parallel to the tool axis, ``slice_spacing_m`` apart
(13.6 µm by default, the paper's slice spacing), centred on the tool scan current when the
volume starts.  The centre is frozen for the whole volume so its slices are mutually consistent
(the trial evaluation reads the needle's final slice from it).  ``ScanScheduler`` interleaves
``interleave`` tracking B-scans between consecutive slices, so the tracked B-scan stream keeps
flowing (at a reduced rate) while a volume is acquired; requests queue in order.

Plain Python and numpy; no I/O.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from services.oct.calibration import GalvoCalibration
from services.oct.scan_planner import MICROSCOPE_PX_M, ScanPlan
from shared.messages import ScanGeometry

MAX_SLICES = 512


class VolumeRequestError(ValueError):
    pass


@dataclass
class VolumeJob:
    request_id: str
    n_slices: int
    slice_spacing_m: float
    slices: list[ScanPlan] = field(default_factory=list)
    offsets_m: list[float] = field(default_factory=list)
    images: list[np.ndarray | None] = field(default_factory=list)
    geometries: list[ScanGeometry | None] = field(default_factory=list)
    centre: ScanPlan | None = None
    requested_at: float = 0.0

    @property
    def next_index(self) -> int | None:
        for i, im in enumerate(self.images):
            if im is None:
                return i
        return None

    @property
    def done(self) -> bool:
        return self.next_index is None

    def volume(self) -> np.ndarray:
        """(n_slices, depth, n_alines) uint8."""
        return np.stack([im for im in self.images if im is not None])


def slice_offsets(n_slices: int, spacing_m: float) -> list[float]:
    """Perpendicular offsets of the slices, centred on zero (the tool scan)."""
    c = 0.5 * (n_slices - 1)
    return [(k - c) * spacing_m for k in range(n_slices)]


@dataclass(frozen=True)
class NextScan:
    kind: str  # "track" or "slice"
    plan: ScanPlan
    job: VolumeJob | None = None
    index: int = -1


class ScanScheduler:
    """Decides, B-scan by B-scan, whether the scanner runs the tracking scan or a volume slice."""

    def __init__(self, interleave: int = 1, max_queued: int = 4, microscope_px_m: float = MICROSCOPE_PX_M) -> None:
        self.interleave = max(0, int(interleave))
        self.max_queued = max_queued
        self.microscope_px_m = microscope_px_m
        self._pending: collections.deque[tuple[str, int, float, float]] = collections.deque()
        self.active: VolumeJob | None = None
        self._since_slice = 0

    def request(self, request_id: str, n_slices: int, slice_spacing_m: float, now: float) -> None:
        if not (1 <= n_slices <= MAX_SLICES):
            raise VolumeRequestError(f"n_slices must be 1..{MAX_SLICES}, got {n_slices}")
        if not (0.0 < slice_spacing_m < 1e-3):
            raise VolumeRequestError(f"slice_spacing_m must be in (0, 1 mm), got {slice_spacing_m}")
        if len(self._pending) >= self.max_queued:
            raise VolumeRequestError(f"{len(self._pending)} volumes already queued")
        self._pending.append((request_id, int(n_slices), float(slice_spacing_m), now))

    @property
    def busy(self) -> bool:
        return self.active is not None or bool(self._pending)

    def next(self, tracking: ScanPlan, cal: GalvoCalibration | None, limits: tuple[np.ndarray, np.ndarray]) -> NextScan:
        """The scan to run next, given the tracking scan planned for now."""
        job: VolumeJob | None
        if self.active is None and self._pending and cal is not None:
            rid, n, spacing, t = self._pending.popleft()
            job = VolumeJob(rid, n, spacing, centre=tracking, requested_at=t)
            job.offsets_m = slice_offsets(n, spacing)
            job.slices = [tracking.slice_offset(o, cal, limits, self.microscope_px_m) for o in job.offsets_m]
            job.images = [None] * n
            job.geometries = [None] * n
            self.active = job
            self._since_slice = self.interleave  # start with a slice
        job = self.active
        if job is not None and self._since_slice >= self.interleave:
            i = job.next_index
            assert i is not None
            self._since_slice = 0
            return NextScan("slice", job.slices[i], job, i)
        self._since_slice += 1
        return NextScan("track", tracking)

    def drop_pending_without_calibration(self) -> list[str]:
        """Requests that cannot run (no calibration): removed and returned."""
        ids = [p[0] for p in self._pending]
        self._pending.clear()
        return ids

    def add_slice(self, scan: NextScan, image: np.ndarray, geometry: ScanGeometry) -> VolumeJob | None:
        """Record an acquired slice; returns the job when its last slice arrived."""
        job = scan.job
        if job is None or job is not self.active:
            return None
        job.images[scan.index] = image
        job.geometries[scan.index] = geometry
        if job.done:
            self.active = None
            return job
        return None
