"""The networks' key-point convention, shared by the labels that train them and the checks that read them.

Each detector reports the needle's tip and a "base" key point a fixed image distance behind it along the
shaft (the labels place it there: ``shared.twin.truth``): ``MICRO_BASE_PX`` full-resolution pixels in the
microscope view at any magnification, ``BSCAN_BASE_PX`` pixels in a B-scan.  The base orients the needle's
axis.  Because its distance from the tip is fixed, a tip and base that lie much closer or farther apart
than that are not one needle: one of the two key points is on something else (a glare, a vessel), and
inference reports the tip as not seen rather than guess which.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

MICRO_BASE_PX = 50.0
MICRO_LABEL_WIDTH_PX = 640  # the labelled frames' width: a wider camera's frames see the spacing in proportion
BSCAN_BASE_PX = 100.0
# How far |tip - base| may depart from MICRO_BASE_PX before the pair is refused: the held-out base error's
# 95th percentile is 16 px and the tip's 5 px (models/microscope.md).
MICRO_SPACING_TOL_PX = 25.0


def spacing_error_px(tip_px: ArrayLike, base_px: ArrayLike, spacing_px: float = MICRO_BASE_PX) -> float:
    """How far the tip-base distance departs from the convention's ``spacing_px`` (inf if either is unknown)."""
    d = np.asarray(tip_px, float) - np.asarray(base_px, float)
    if not np.isfinite(d).all():
        return float("inf")
    return abs(float(np.hypot(d[0], d[1])) - spacing_px)
