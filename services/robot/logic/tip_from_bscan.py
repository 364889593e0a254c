"""The tip in the microscope image placed from a B-scan, while the microscope network does not see it.

A specular glare over a vessel can hide the tip from the microscope network for seconds, often just
where the operator put the goal; the OCT is blind to glare, and its B-scan runs along the needle's
axis through the tip.  A B-scan that shows the tip confidently therefore places it in the microscope
image: the scan line at the tip's column (``BScanPerception.tip_image_px``; on the twin 0.8 px from
the truth at the median, 1.5 px at the 90th percentile, against 0.5 and 1.0 px for the network
where it sees the tip).  ``TipFromBScan`` turns such a B-scan into a microscope detection
(``from_bscan``, ``estimated``) captured when the B-scan was, as long as the newest detection the
network sent is recent and has no trusted tip: not seen, and no longer placed from the base by
inference (``tool_detection.tip_estimated``, for 1.5 s after the last confident pair): standing in
for those as well made navigation 2-13 s longer on the twin (default and breathing-strong, seed
10000).  The servo steers on it without updating the image Jacobian; navigation may end aligned on
it; the motion check and the supervisor's age limit judge it like any other detection (its age is
the B-scan's).  A tip the B-scan shows outside the image, or a B-scan without the scan line's place
in the image, places nothing.  Plain class; no I/O.
"""

from __future__ import annotations

from dataclasses import replace

from services.robot.logic.types import BScanPerception, MicroscopeDetection


class TipFromBScan:
    def __init__(self, min_confidence: float, camera_gap_s: float) -> None:
        self.min_confidence = min_confidence
        self.camera_gap_s = camera_gap_s  # the network's newest detection must be at most this old
        self.network: MicroscopeDetection | None = None  # the newest detection from the network
        self.placed = 0

    def _network_has_tip(self) -> bool:
        """The network's newest detection has a trusted tip, seen or placed from the base (for a few frames
        inference places a lost tip from the confident base; this takes over once that ran out)."""
        d = self.network
        return d is not None and d.tip_px is not None and d.confidence >= self.min_confidence

    def fill(
        self, t: float, detection: MicroscopeDetection | None, bscan: BScanPerception | None
    ) -> MicroscopeDetection | None:
        """This cycle's microscope detection: the network's, or one placed from ``bscan`` in its stead."""
        if detection is not None:
            self.network = detection
        last = self.network
        if bscan is None or last is None or self._network_has_tip():
            return detection
        if t - last.received_t > self.camera_gap_s or bscan.tip_px is None or bscan.confidence < self.min_confidence:
            return detection
        tip = bscan.tip_image_px()
        w, h = last.image_size
        if tip is None or not (0.0 <= tip[0] <= w - 1 and 0.0 <= tip[1] <= h - 1):
            return detection
        self.placed += 1
        return replace(
            last,
            received_t=t,
            latency_s=max(0.0, t - bscan.capture_t),
            tip_px=(float(tip[0]), float(tip[1])),
            base_px=last.base_px if last.base_px is not None else (float(tip[0]), float(tip[1])),
            confidence=float(bscan.confidence),
            estimated=True,
            from_bscan=True,
        )
