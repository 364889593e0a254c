"""The microscope's zoom as a live quantity: image positions at one magnification seen at another.

A zoom scales the image about the principal point, which lies within a few pixels of the image
centre on a surgical microscope; a point at ``x`` at magnification ``m0`` appears at
``c + (m1 / m0) (x - c)`` at ``m1``.  Camera drivers that read the zoom encoder report the
magnification with each frame (``CameraFrame.magnification``, passed on in ``ToolDetection``); 0 means
not reported, and then nothing is rescaled here (the robot's Broyden update absorbs the change).  The
camera node measures ``c`` from the images at each zoom change (``services/camera/zoom_centre.py``)
and sends it with every frame (``zoom_centre_px``; empty until measured, and then the image centre
stands in): at a quarter zoom step, five pixels between the two are more than a pixel of goal.
"""

from __future__ import annotations

import math

import numpy as np

#: Ratios closer to 1 than this are no zoom change (encoder noise).
ZOOM_EPS = 1e-3
#: No surgical microscope zooms outside this range of its nominal setting: anything else is bad input.
MAG_RANGE = (0.05, 50.0)


def known(magnification: float | None) -> bool:
    """A reported magnification to act on: finite and within ``MAG_RANGE`` (0 means not reported)."""
    return magnification is not None and math.isfinite(magnification) and MAG_RANGE[0] <= magnification <= MAG_RANGE[1]


def ratio(now: float | None, then: float | None) -> float:
    """``now / then`` when both magnifications are known, else 1 (nothing to rescale)."""
    if not (known(now) and known(then)):
        return 1.0
    r = float(now) / float(then)  # type: ignore[arg-type]
    return 1.0 if abs(r - 1.0) < ZOOM_EPS else r


def image_centre(width: int, height: int) -> np.ndarray:
    return np.array([(width - 1) / 2.0, (height - 1) / 2.0])


def centre(measured_px: np.ndarray | tuple[float, float] | None, width: int, height: int) -> np.ndarray:
    """The zoom centre to scale about: the measured one when it lies inside the image, else the image centre."""
    if measured_px is not None:
        c = np.asarray(measured_px, float).reshape(-1)
        if c.shape == (2,) and np.all(np.isfinite(c)) and 0 <= c[0] <= width - 1 and 0 <= c[1] <= height - 1:
            return c
    return image_centre(width, height)


def rescale(x_px: np.ndarray, r: float, centre_px: np.ndarray) -> np.ndarray:
    """Where a point seen at ``x_px`` appears after the image zoomed by ``r`` about ``centre_px``."""
    c = np.asarray(centre_px, float)
    return c + r * (np.asarray(x_px, float) - c)
