"""Retinal layer rows at one B-scan column, from a per-A-line segmentation.

Right below the needle the B-scan is shadowed, so the layers under the tip are often not segmented.
The retina is smooth over a few tens of µm: a row at an unsegmented column is estimated by a straight
line fitted to the segmented columns within ``reach_cols`` (at least ``min_support`` of them).  The
robot's depth reasoning and the OCT planner's parallax correction both read layers this way.
"""

from __future__ import annotations

import numpy as np

LAYER_REACH_COLS = 24
LAYER_MIN_SUPPORT = 6


def layer_row_at(
    rows: np.ndarray,
    valid: np.ndarray,
    col: float,
    reach_cols: int = LAYER_REACH_COLS,
    min_support: int = LAYER_MIN_SUPPORT,
) -> float | None:
    """The layer's row at column ``col``: segmented there, or fitted from segmented columns nearby; None
    outside the B-scan or with too few segmented columns near it."""
    rows = np.asarray(rows, float)
    c = int(round(col))
    if not 0 <= c < len(rows):
        return None
    ok = np.asarray(valid, bool) & np.isfinite(rows)
    if ok[c]:
        return float(rows[c])
    lo, hi = max(0, c - reach_cols), min(len(rows), c + reach_cols + 1)
    cols = np.flatnonzero(ok[lo:hi]) + lo
    if len(cols) < min_support:
        return None
    slope, icpt = np.polyfit(cols.astype(float), rows[cols], 1)
    return float(slope * c + icpt)
