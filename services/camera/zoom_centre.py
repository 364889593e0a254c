"""The point the microscope's zoom scales the image about, measured from the images at each zoom change.

A zoom scales the image about the optics' principal point, a few pixels off the image centre; a goal
or a galvo calibration carried across a zoom step of ratio ``r`` about the wrong centre lands
``|1 - r|`` times that offset away (five pixels at a quarter step: more than a pixel, some 20 µm at
the lower zoom).  When the camera reports a zoom change, ``ZoomCentre`` matches ORB features of the
last frame at the old zoom with the first at the new one; the retina barely moves between two
frames, so each match gives ``x1 - r x0 = (1 - r) c``, and the robust mean of those over the matches
(median, then the mean of the matches within ``inlier_px`` of it) gives ``c`` to about a pixel on
the twin.  The retina's own motion from one frame to the next, measured between the two frames
before the change, is taken out.  Each measurement counts with weight ``(1 - r)^2`` (its precision:
a small step divides the match noise by a small number), and the centre kept is their weighted
mean, a property of the optics that every later zoom change refines.

Where the zoom is only estimated from the images, the centre is not measured: the fixed point of the
similarity fitted against a 0.4 s old reference lay up to 9 px off on the twin (the scale's 0.3 %
error and the eye's motion over a small ``1 - r``), worse than the image centre.  Plain class:
frames in, a centre out; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared import zoom


@dataclass(frozen=True)
class ZoomCentreConfig:
    min_step: float = 0.03  # |1 - r| below this tells too little (the match noise over a small number)
    min_matches: int = 40  # inlier matches for a measurement to count
    inlier_px: float = 2.0  # a match's x1 - r x0 this far from the median is the needle or a false match
    n_features: int = 1000


class ZoomCentre:
    def __init__(self, config: ZoomCentreConfig | None = None) -> None:
        self.c = config or ZoomCentreConfig()
        self._orb = cv2.ORB.create(nfeatures=self.c.n_features, fastThreshold=5)
        self._clahe = cv2.createCLAHE(2.0, (8, 8))
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self._prev: list[tuple[np.ndarray, float]] = []  # the last two frames and their reported magnifications
        self._sum = np.zeros(2)
        self._weight = 0.0
        self.measurements = 0

    @property
    def centre_px(self) -> np.ndarray | None:
        """The measured zoom centre [u, v] (px), None until a zoom change was measured."""
        return None if self._weight <= 0 else self._sum / self._weight

    def observe(self, image: np.ndarray, magnification: float | None) -> None:
        """A frame with the magnification its camera reported (None: not reported)."""
        if not zoom.known(magnification):
            self._prev = []
            return
        mag = float(magnification)  # type: ignore[arg-type]
        if self._prev:
            r = zoom.ratio(mag, self._prev[-1][1])
            if abs(1.0 - r) >= self.c.min_step:
                drift = self.drift(*self._prev) if len(self._prev) == 2 else np.zeros(2)
                c = self.measure(self._prev[-1][0], image, r, drift)
                if c is not None:
                    self.add(c, r)
        self._prev = [*self._prev[-1:], (image, mag)]

    def add(self, centre_px: np.ndarray, r: float) -> None:
        """One measurement of the centre, from a zoom change of ratio ``r``."""
        w = (1.0 - r) ** 2
        self._sum += w * np.asarray(centre_px, float)
        self._weight += w
        self.measurements += 1

    def drift(self, older: tuple[np.ndarray, float], newer: tuple[np.ndarray, float]) -> np.ndarray:
        """How far the retina moved in the image from one frame to the next at one zoom (px): the eye's
        breathing and drift, which would otherwise read as ``(1 - r)`` times a centre shift."""
        if zoom.ratio(newer[1], older[1]) != 1.0:
            return np.zeros(2)
        u = self._shifts(older[0], newer[0], 1.0)
        return np.zeros(2) if u is None else u

    def measure(self, before: np.ndarray, after: np.ndarray, r: float, drift_px: np.ndarray) -> np.ndarray | None:
        """The centre about which ``after`` is ``before`` zoomed by ``r`` after the retina moved ``drift_px``
        (at the old zoom); None when the images do not match."""
        u = self._shifts(before, after, r)
        if u is None:
            return None
        c = (u - r * np.asarray(drift_px, float)) / (1.0 - r)
        h, w = after.shape[:2]
        return c if 0 <= c[0] <= w - 1 and 0 <= c[1] <= h - 1 else None

    def _shifts(self, before: np.ndarray, after: np.ndarray, r: float) -> np.ndarray | None:
        """The robust mean of ``x1 - r x0`` over the matched features of two frames; None when too few match."""
        k0, d0 = self._features(before)
        k1, d1 = self._features(after)
        if d0 is None or d1 is None:
            return None
        matches = self._bf.match(d0, d1)
        if len(matches) < self.c.min_matches:
            return None
        p0 = np.array([k0[x.queryIdx].pt for x in matches])
        p1 = np.array([k1[x.trainIdx].pt for x in matches])
        u = p1 - r * p0  # the same for every retinal point; the needle's matches and false ones scatter
        inl = np.linalg.norm(u - np.median(u, axis=0), axis=1) < self.c.inlier_px
        return u[inl].mean(axis=0) if int(inl.sum()) >= self.c.min_matches else None

    def _features(self, image: np.ndarray) -> tuple[list, np.ndarray | None]:
        g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        kps, des = self._orb.detectAndCompute(self._clahe.apply(g), None)
        return list(kps), des
