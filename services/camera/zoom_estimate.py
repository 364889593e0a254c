"""The microscope's zoom from the images, for cameras that do not report it.

A zoom scales the image about its centre; the retina's vessels and texture stay put between frames
(the eye drifts slowly, the needle is a small part of the view).  ``ZoomEstimator`` matches ORB
features of a reference frame (grey, half size, contrast-equalised) with the current one every
``period_s`` and fits a similarity transform with RANSAC (``cv2.estimateAffinePartial2D``): its scale
times the reference's magnification is the magnification now (±0.5 % on the twin).  The reported
value changes only when ``confirm`` estimates in a row differ from it by more than ``threshold``, so
it is piecewise constant (each change rescales the robot's Jacobian and the OCT's planning); the
reference is replaced by a frame at the reported zoom once it is ``refresh_s`` old or the match
thins out.  It starts at the nominal zoom (1): the galvo calibration of such a camera is taken to
be made there.  Plain class: frames in, a magnification out; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class ZoomEstimateConfig:
    period_s: float = 0.2
    threshold: float = 0.03  # relative change that counts as a zoom (the servo absorbs less)
    confirm: int = 2
    min_inliers: int = 25
    refresh_s: float = 5.0
    refresh_inliers: int = 120
    n_features: int = 500


class ZoomEstimator:
    def __init__(self, config: ZoomEstimateConfig | None = None) -> None:
        self.c = config or ZoomEstimateConfig()
        self._orb = cv2.ORB.create(nfeatures=self.c.n_features, fastThreshold=5)
        self._clahe = cv2.createCLAHE(2.0, (8, 8))
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
        self.magnification = 1.0
        self._ref: tuple[list, np.ndarray, float, float] | None = None  # keypoints, descriptors, magnification, time
        self._last_t = -np.inf
        self._pending: list[float] = []
        self.changes = 0
        self.last_estimate: float | None = None

    def _features(self, image: np.ndarray) -> tuple[list, np.ndarray | None]:
        g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        h, w = g.shape[:2]
        g = cv2.resize(g, (max(1, w // 2), max(1, h // 2)), interpolation=cv2.INTER_AREA)
        kps, des = self._orb.detectAndCompute(self._clahe.apply(g), None)
        return list(kps), des

    def update(self, image: np.ndarray, t: float) -> float:
        """The magnification of ``image`` (captured at ``t``) as reported from now on."""
        if t - self._last_t < self.c.period_s - 1e-6:
            return self.magnification
        self._last_t = t
        kps, des = self._features(image)
        if des is None or len(kps) < self.c.min_inliers:
            return self.magnification
        if self._ref is None:
            self._ref = (kps, des, self.magnification, t)
            return self.magnification
        rk, rd, rmag, rt = self._ref
        scale, inliers = self._scale(rk, rd, kps, des)
        if scale is None:
            return self.magnification
        est = rmag * scale
        self.last_estimate = est
        if abs(est / self.magnification - 1.0) > self.c.threshold:
            self._pending.append(est)
            if len(self._pending) >= self.c.confirm:
                self.magnification = float(np.median(self._pending))
                self._pending = []
                self.changes += 1
                self._ref = (kps, des, self.magnification, t)
        else:
            self._pending = []
            if t - rt > self.c.refresh_s or inliers < self.c.refresh_inliers:
                self._ref = (kps, des, self.magnification, t)
        return self.magnification

    def _scale(self, rk: list, rd: np.ndarray, kps: list, des: np.ndarray) -> tuple[float | None, int]:
        matches = self._bf.match(rd, des)
        if len(matches) < self.c.min_inliers:
            return None, 0
        src = np.array([rk[x.queryIdx].pt for x in matches], np.float32)
        dst = np.array([kps[x.trainIdx].pt for x in matches], np.float32)
        A, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=2.0)
        n = int(inl.sum()) if inl is not None else 0
        if A is None or n < self.c.min_inliers:
            return None, n
        return float(np.sqrt(abs(np.linalg.det(A[:, :2])))), n
