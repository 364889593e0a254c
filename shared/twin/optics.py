"""Optics of the simulated microscope-integrated OCT: camera projection and galvo mapping.

The microscope head (camera and OCT share the objective) has a focal point ``F`` on the retina and
axes ``x_c`` (image columns), ``y_c`` (image rows) and ``z_c`` (viewing direction, down), rotated by
an unknown yaw about the robot's Z axis and tilted a few degrees from it.  The camera is a pinhole
``working_distance_m`` above ``F`` (nearly orthographic) with radial lens distortion about the
principal point.  The OCT beam is telecentric along ``z_c``; the galvo voltages put it at focal-plane
coordinates ``(a, b) = G V + g0 + cubic(V)`` along ``(x_c, y_c)``, so in the undistorted image
``X = R V + T`` with ``R = (m / pixel) G`` and ``T = (m / pixel) g0 + principal point``.  The lens
distortion and the cubic term are the small nonlinearity the linear calibration cannot capture.

Moving the microscope moves camera and OCT together (shared objective), so R and T do not change;
the magnification is a camera-side zoom, so R and T scale with it about the principal point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import rot2, rot_z
from shared.twin.config import TwinConfig


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


@dataclass
class CameraPose:
    """Where the microscope head is and how the camera is set, at one instant."""

    F: np.ndarray  # (3,) focal point (robot frame, m)
    Rwc: np.ndarray  # (3, 3) columns x_c, y_c, z_c in the robot frame
    f_px: float  # focal length in pixels (includes magnification)
    pp: np.ndarray  # (2,) principal point (px)
    k1: float
    k2: float
    dist_r: float  # distortion normalisation radius (px)
    wd: float  # working distance (m)
    mag: float

    @property
    def C(self) -> np.ndarray:
        return self.F - self.wd * self.Rwc[:, 2]

    # ---- projection ----
    def to_cam(self, P: np.ndarray) -> np.ndarray:
        return (np.asarray(P, dtype=np.float64) - self.C) @ self.Rwc

    def distort(self, uv: np.ndarray) -> np.ndarray:
        d = uv - self.pp
        r2 = (d * d).sum(axis=-1, keepdims=True) / self.dist_r**2
        return self.pp + d * (1.0 + self.k1 * r2 + self.k2 * r2 * r2)

    def undistort(self, uv: np.ndarray, iters: int = 8) -> np.ndarray:
        d_d = uv - self.pp
        d = d_d.copy()
        for _ in range(iters):
            r2 = (d * d).sum(axis=-1, keepdims=True) / self.dist_r**2
            d = d_d / (1.0 + self.k1 * r2 + self.k2 * r2 * r2)
        return self.pp + d

    def project(self, P: np.ndarray) -> np.ndarray:
        """Robot-frame points (..., 3) -> distorted pixel coordinates (..., 2) as (u = col, v = row)."""
        pc = self.to_cam(P)
        uv = self.pp + self.f_px * pc[..., :2] / pc[..., 2:3]
        return self.distort(uv)

    def project_depth(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pc = self.to_cam(P)
        uv = self.pp + self.f_px * pc[..., :2] / pc[..., 2:3]
        return self.distort(uv), pc[..., 2]

    def rays(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distorted pixels (n, 2) -> (origin (3,), unit directions (n, 3)) in the robot frame."""
        u = self.undistort(uv)
        xn = (u - self.pp) / self.f_px
        d = np.concatenate([xn, np.ones((len(xn), 1))], axis=1) @ self.Rwc.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.C, d

    def focal_plane_point(self, ab: np.ndarray) -> np.ndarray:
        """Focal-plane coordinates (..., 2) along (x_c, y_c) -> robot-frame points (..., 3)."""
        ab = np.asarray(ab, dtype=np.float64)
        return self.F + ab[..., 0:1] * self.Rwc[:, 0] + ab[..., 1:2] * self.Rwc[:, 1]

    def height_above_focus(self, P: np.ndarray) -> np.ndarray:
        """Distance (m) of points above the focal plane, measured against the viewing direction."""
        return -(np.asarray(P) - self.F) @ self.Rwc[:, 2]


def camera_rotation(cfg: TwinConfig, yaw_deg: float | None = None) -> np.ndarray:
    c = cfg.camera
    yaw = np.deg2rad(c.yaw_deg if yaw_deg is None else yaw_deg)
    base = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]).T  # columns x_c, y_c, z_c
    R = rot_z(yaw) @ base
    if c.mirror:  # a mirrored image: the image columns run the other way
        R = R @ np.diag([-1.0, 1.0, 1.0])
    az = np.deg2rad(c.tilt_azimuth_deg)
    tilt = _axis_angle(np.array([np.cos(az), np.sin(az), 0.0]), np.deg2rad(c.tilt_deg))
    return tilt @ R


@dataclass
class Galvo:
    """Voltage -> beam position in the focal plane (m, along the camera axes x_c, y_c)."""

    G: np.ndarray  # (2, 2) m/V
    g0: np.ndarray  # (2,) m
    cubic: float
    v_min: np.ndarray
    v_max: np.ndarray
    scale: float

    @classmethod
    def from_config(cls, cfg: TwinConfig) -> Galvo:
        g = cfg.galvo
        G = g.scale_m_per_v * rot2(np.deg2rad(g.angle_deg)) @ np.array([[1.0, g.skew], [0.0, g.aspect]])
        return cls(
            G=G,
            g0=np.asarray(g.offset_m, float),
            cubic=float(g.cubic),
            v_min=np.asarray(g.v_min, float),
            v_max=np.asarray(g.v_max, float),
            scale=float(g.scale_m_per_v),
        )

    def beam(self, V: np.ndarray) -> np.ndarray:
        """(..., 2) volts -> (..., 2) focal-plane metres, including the small cubic nonlinearity."""
        V = np.asarray(V, dtype=np.float64)
        vfull = float(np.max(np.abs(np.concatenate([self.v_min, self.v_max]))))
        r2 = (V * V).sum(axis=-1, keepdims=True) / vfull**2
        lin = V @ self.G.T + self.g0
        return lin + self.cubic * r2 * (V @ self.G.T)

    def clamp_scan(self, v0: np.ndarray, dv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clamp both scan end points into the voltage limits; returns the applied (v0, dv)."""
        a = np.clip(np.asarray(v0, float) - np.asarray(dv, float), self.v_min, self.v_max)
        b = np.clip(np.asarray(v0, float) + np.asarray(dv, float), self.v_min, self.v_max)
        return (a + b) / 2.0, (b - a) / 2.0
