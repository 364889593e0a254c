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
